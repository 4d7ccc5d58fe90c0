"""fdrl_jax: federated deep RL with self-regulating training (sparse training + auxiliary model)."""
__version__ = "0.1.0"

# Imported on first use: `fdrl_jax.config` and `fdrl_jax.flags` import no JAX, so that what needs only them
# (a Flower ClientApp process, which hands its message to a warm worker) starts without it.
_EXPORTS = {
    "ClientState": "fdrl_jax.client", "make_client_update": "fdrl_jax.client",
    "AuxConfig": "fdrl_jax.config", "Config": "fdrl_jax.config", "ConfigError": "fdrl_jax.config",
    "EnvConfig": "fdrl_jax.config", "SparseConfig": "fdrl_jax.config", "TD3Config": "fdrl_jax.config",
    "validate": "fdrl_jax.config",
    "Program": "fdrl_jax.program", "make_program": "fdrl_jax.program",
    "FedState": "fdrl_jax.round",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'fdrl_jax' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
