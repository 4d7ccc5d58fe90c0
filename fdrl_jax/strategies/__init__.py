"""Federated strategies behind one interface; ST wraps any of them."""
import dataclasses

from fdrl_jax.strategies.base import Strategy, average_network, is_network, uniform_weights
from fdrl_jax.strategies.afedpg import make_afedpg
from fdrl_jax.strategies.fedkl import make_fedkl
from fdrl_jax.strategies.frd import make_frd
from fdrl_jax.strategies.frl import make_frl
from fdrl_jax.strategies.qavg import make_qavg
from fdrl_jax.strategies.sccd import make_sccd
from fdrl_jax.strategies.shared_aux import with_shared_aux
from fdrl_jax.strategies.sparse_training import with_sparse_training

BASE_STRATEGIES = {"qavg": make_qavg, "frl": make_frl, "fedkl": make_fedkl, "frd": make_frd, "afedpg": make_afedpg,
                   "sccd": make_sccd}
NEEDS_ENV = ("frd", "sccd")  # factories that take (config, env) first
LOCAL_AUX = ("frd",)  # methods that share no weights: their auxiliary models stay local


def make_strategy(config, env=None) -> Strategy:
    """The config's method, with the auxiliary model in its payload under AM (`aux.share aggregate`, for the
    methods that share weights) and wrapped by ST when `config.st` (AM's steps act inside the client update).
    `env`: the clients' environment, needed by FRD (its public states) and SCCD (its split critics)."""
    options = dataclasses.asdict(getattr(config, config.method)) if hasattr(config, config.method) else {}
    options["average"] = config.sparse.average if config.st else "mean"
    factory = BASE_STRATEGIES[config.method]
    if config.method in NEEDS_ENV:
        if env is None:
            raise ValueError(f"method {config.method}: make_strategy(config, env) needs the environment")
        strategy = factory(config, env, **options)
    else:
        strategy = factory(**options)
    if config.am and config.aux.share == "aggregate" and config.method not in LOCAL_AUX:
        strategy = with_shared_aux(strategy, options["average"])
    if config.st:
        strategy = with_sparse_training(strategy, config.sparse.prune)
    return strategy


__all__ = [
    "Strategy",
    "average_network",
    "is_network",
    "uniform_weights",
    "make_qavg",
    "make_frl",
    "make_fedkl",
    "make_frd",
    "make_afedpg",
    "make_sccd",
    "with_sparse_training",
    "with_shared_aux",
    "make_strategy",
    "BASE_STRATEGIES",
]
