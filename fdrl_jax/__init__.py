"""fdrl_jax: federated deep RL with self-regulating training (sparse training + auxiliary model)."""
__version__ = "0.1.0"

from fdrl_jax.client import ClientState, make_client_update
from fdrl_jax.config import AuxConfig, Config, ConfigError, EnvConfig, SparseConfig, TD3Config, validate
from fdrl_jax.program import Program, make_program
from fdrl_jax.round import FedState

__all__ = [
    "AuxConfig", "ClientState", "Config", "ConfigError", "EnvConfig", "FedState", "Program", "SparseConfig",
    "TD3Config", "make_client_update", "make_program", "validate",
]
