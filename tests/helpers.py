"""Small configurations and an independent NumPy forward pass for hand-checking the networks."""
import jax
import numpy as np

import envs
from fdrl_jax.config import Config, SparseConfig, TD3Config, validate


def small_config(**changes) -> Config:
    td3 = changes.pop("td3", TD3Config(hidden=16, batch_size=8, warmup_steps=10))
    sparse_cfg = changes.pop("sparse", SparseConfig(sparsity=0.5, topology_interval=5))
    base = Config(task="pendulum", clients=3, rounds=4, local_steps=10, chunk_rounds=2, td3=td3, sparse=sparse_cfg)
    return validate(base.replace(**changes))


def make_env(config: Config) -> envs.DynamicEnv:
    return envs.make_env(config.task, config.env)


def np_mlp(params: dict, masks: dict, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ReLU MLP from SparseMLP's variables: returns (output, last hidden)."""
    layers = params["SparseMLP_0"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    h = np.asarray(x, np.float64)
    for i, name in enumerate(names):
        w = np.asarray(layers[name]["kernel"], np.float64) * np.asarray(masks["SparseMLP_0"][name]["kernel"])
        out = h @ w + np.asarray(layers[name]["bias"], np.float64)
        if i < len(names) - 1:
            h = np.maximum(out, 0.0)
    return out, h


def index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)
