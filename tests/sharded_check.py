"""Run by tests/test_sharding.py in a fresh interpreter with 8 fake CPU devices (XLA_FLAGS is read at
import): one chunk of rounds of each method, unsharded and sharded over each device count asked for.

    python tests/sharded_check.py 1,2,8 Ours+QAvg FRD"""
import json
import sys

import jax
import numpy as np

import envs
from fdrl_jax import sharding
from fdrl_jax.config import Config, SparseConfig, TD3Config, validate
from fdrl_jax.round import _make_chunk, _make_federation
from fdrl_jax.strategies import make_strategy


def metrics_of(config, devices):
    env = envs.make_env(config.task, config.env)
    fed = _make_federation(config, env, make_strategy(config, env))
    keys = jax.random.split(jax.random.key(0), 2)  # two runs: the runs axis stays whole
    mesh = None if devices is None else sharding.client_mesh(devices)
    chunk, init, _ = sharding.jit_sharded(_make_chunk(fed.round, 2, 2), jax.vmap(fed.init), (keys,), mesh)
    state = init(keys)
    hlo = chunk.lower(state, 0).compile().as_text()
    leaves = jax.tree.leaves(state.clients)  # measured before the call: the state is donated to it
    first = leaves[0].addressable_shards[0].device
    on_first = sum(s.data.nbytes for x in leaves for s in x.addressable_shards if s.device == first)
    share = on_first / sum(x.nbytes for x in leaves)  # of the clients' state, held by one device
    _, metrics = chunk(state, 0)
    return jax.tree.map(np.asarray, metrics), hlo, share


out = {}
device_counts = [int(n) for n in sys.argv[1].split(",")]
for method in sys.argv[2:]:
    config = validate(Config(task="pendulum", method=method, clients=8, rounds=2, local_steps=12, chunk_rounds=2,
                             td3=TD3Config(hidden=16, batch_size=8, warmup_steps=4),
                             sparse=SparseConfig(topology_interval=4)))
    reference, _, _ = metrics_of(config, None)
    for devices in device_counts:
        metrics, hlo, share = metrics_of(config, devices)
        # differences relative to each metric's scale (not elementwise: aux_l2 = tanh(J2 - J1) is a
        # difference of near-equal numbers, whose own relative error is large at float32 rounding)
        worst = max(float(np.max(np.abs(metrics[k] - reference[k])) / max(1.0, float(np.max(np.abs(reference[k])))))
                    for k in reference)
        exact = all(np.array_equal(metrics[k], reference[k]) for k in reference)
        out[f"{method}/{devices}"] = {"worst_rel": worst, "bit_equal": exact,
                                      "all_reduce": "all-reduce" in hlo, "all_gather": "all-gather" in hlo,
                                      "clients_share": share}
print(json.dumps(out))
