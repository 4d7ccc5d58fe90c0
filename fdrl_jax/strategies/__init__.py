"""Federated strategies behind one interface; ST wraps any of them."""
from fdrl_jax.strategies.base import Strategy, average_network, is_network, uniform_weights
from fdrl_jax.strategies.qavg import make_qavg
from fdrl_jax.strategies.sparse_training import with_sparse_training

BASE_STRATEGIES = {"qavg": make_qavg}


def make_strategy(config) -> Strategy:
    """The config's method, wrapped by ST when `config.st` (AM acts inside the client update)."""
    strategy = BASE_STRATEGIES[config.method](average=config.sparse.average if config.st else "mean")
    if config.st:
        strategy = with_sparse_training(strategy, config.sparse.prune)
    return strategy


__all__ = [
    "Strategy",
    "average_network",
    "is_network",
    "uniform_weights",
    "make_qavg",
    "with_sparse_training",
    "make_strategy",
    "BASE_STRATEGIES",
]
