"""Small configurations, an independent NumPy forward pass for hand-checking the networks, and readers of
compiled HLO text for the tests that count buffer copies."""
import dataclasses
import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np

import envs
from fdrl_jax.config import Config, SparseConfig, TD3Config, validate
from fdrl_jax.round import _make_chunk, _make_federation
from fdrl_jax.strategies import make_strategy


# The smallest run of the CLI and runner tests, as config fields and as `fdrl run` flags: tests that only
# need some run share this one, whose programs the session's compilation cache then holds after the first.
TINY = dict(method="QAvg", rounds=4, local_steps=5, chunk_rounds=1, seeds=2, clients=2,
            td3=TD3Config(hidden=8, batch_size=4, warmup_steps=3))
TINY_ARGV = ["--method", "QAvg", "--rounds", "4", "--local-steps", "5", "--chunk-rounds", "1", "--seeds", "2",
             "--clients", "2", "--td3.hidden", "8", "--td3.batch-size", "4", "--td3.warmup-steps", "3"]


# TINY's run as a grid file: QAvg and ST+QAvg at two noise levels (two programs of two batched cells each)
def tiny_grid(name: str) -> str:
    return f"""name = "{name}"
[base]  # TINY's run: its programs are the session's from other tests
task = "pendulum"
clients = 2
seeds = 2
rounds = 4
local_steps = 5
chunk_rounds = 1
[base.td3]
hidden = 8
batch_size = 4
warmup_steps = 3
[grid]
method = ["QAvg", "ST+QAvg"]
"env.obs_noise" = [0.0, 1.0]
"""


def small_config(**changes) -> Config:
    td3 = changes.pop("td3", TD3Config(hidden=16, batch_size=8, warmup_steps=10))
    sparse_cfg = changes.pop("sparse", SparseConfig(sparsity=0.5, topology_interval=5))
    base = Config(task="pendulum", clients=3, rounds=4, local_steps=10, chunk_rounds=2, td3=td3, sparse=sparse_cfg)
    return validate(base.replace(**changes))


def short_episodes(monkeypatch, task: str, steps: int = 50) -> None:
    """Registers `task` with episodes cut at `steps` for one test. Evaluation steps whole episodes: 1000
    MuJoCo or 2000 host steps per client check nothing in a test of a run's plumbing that 50 do not (the
    time limit has its own tests in test_envs.py and test_evaluation.py)."""
    monkeypatch.setitem(envs.TASKS, task, dataclasses.replace(envs.TASKS[task], max_episode_steps=steps))


# Three clients' physics for the MuJoCo tests: nominal, heavier and slipperier, lighter and grippier
PHYSICS = {"mass": np.array([1.0, 1.3, 0.8], np.float32), "friction": np.array([1.0, 0.7, 1.2], np.float32)}
ROLLOUT_STEPS = 20


def rollout_actions(act_dim: int, seed: int = 1) -> jax.Array:
    return jax.random.uniform(jax.random.key(seed), (ROLLOUT_STEPS, 3, act_dim), minval=-1, maxval=1)


@functools.partial(jax.jit, static_argnums=0)
def task_rollout(task: envs.Task, keys, physics, actions):
    """Three clients of `task`, each reset from its key with its physics, then stepped through `actions`
    (steps, clients, act_dim): (reset observations, (observations, rewards, terminations) per step). One
    program per task: the MuJoCo tests of one task share it (and the session's compilation cache)."""
    def body(state, action):
        state, reward, terminated = jax.vmap(task.step)(state, action, physics)
        return state, (task.observe(state, None), reward, terminated)

    first = jax.vmap(task.reset)(keys, physics)
    return task.observe(first, None), jax.lax.scan(body, first, actions)[1]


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


def key_data(tree):
    """`tree` with its typed PRNG keys as their raw data, for comparing trees that hold keys."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x, tree)


def index(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def compiled_local_phase(config: Config) -> tuple[str, object]:
    """(HLO text of the compiled, vmapped, donated local phase from step 10, the abstract client state)."""
    env = make_env(config)
    fed = _make_federation(config, env, make_strategy(config, env))
    state = jax.eval_shape(fed.init, jax.random.key(0)).clients
    local = jax.vmap(fed.client.local_phase, in_axes=(0, None))
    return jax.jit(local, donate_argnums=0).lower(state, jnp.int32(10)).compile().as_text(), state


def hlo_computations(hlo_text: str) -> tuple[dict[str, str], set[str]]:
    """(each computation's text by name, the names of fusion computations) of a compiled module."""
    comps = {}
    for comp in re.split(r"\n(?=\S)", hlo_text):
        head = re.match(r"(?:ENTRY )?%?([\w.\-]+)", comp)
        if head is not None:
            comps[head.group(1)] = comp
    return comps, set(re.findall(r"kind=k\w+, calls=%?([\w.\-]+)", hlo_text))


def copied_bytes(computation: str, dtype: str) -> int:
    """Bytes written by the `dtype` copy instructions of one computation's text."""
    size = 1 if dtype == "pred" else int(re.search(r"\d+", dtype).group()) // 8
    return sum(size * math.prod(int(d) for d in dims.split(",") if d)
               for dims in re.findall(rf"= {dtype}\[([\d,]*)\]\S* copy\(", computation))


def run_rounds(config, rounds_per_chunk=2, seeds=1, flat=False):
    """(final state, metrics (runs, rounds, clients) as NumPy, trace counts) of `config` in chunks, the
    chunk jitted once (its traces counted)."""
    env = make_env(config)
    fed = _make_federation(config, env, make_strategy(config, env))
    traces = {"chunk": 0}
    chunk_fn = _make_chunk(fed.round, rounds_per_chunk, config.rounds, fed.runs_round if flat else None)

    def counted(state, start):
        traces["chunk"] += 1
        return chunk_fn(state, start)

    chunk = jax.jit(counted, donate_argnums=0)
    state = jax.jit(jax.vmap(fed.init))(jax.random.split(jax.random.key(config.seed), seeds))
    metrics = []
    for start in range(0, config.rounds, rounds_per_chunk):
        state, m = chunk(state, start)
        metrics.append(jax.tree.map(np.asarray, m))
    metrics = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1)[:, : config.rounds], *metrics)
    return state, metrics, traces
