"""Where the env piece's time goes on MuJoCo C (`--env.backend mujoco`), per batch of K environments:

- `env`: the env piece as `fdrl bench --pieces` times it (DynamicEnv.step of every client, looped in one
  jitted call with its carry donated);
- `callback`: a `jax.pure_callback` of the pipeline's shapes and vmap method whose host function only
  makes its outputs: the transfers both ways and the callback's own latency, no physics;
- `physics`: HostPhysics.step called from NumPy on K slots (MuJoCo C and the thread pool, no JAX), and
  `physics_1_thread` the same on one thread;
- `rest`: env - callback - physics, Brax's task code around the call and the kernels between.

All in ms per env step of the whole batch (medians of --repeats calls). `--trace DIR` also writes a
`jax.profiler` trace of the env loop (open it in TensorBoard's profile plugin or Perfetto). One row per K
on the console; `--out FILE` writes them as JSON.

    python benchmarks/profile_env.py --task halfcheetah --batches 5,500 --steps 200 --trace traces/
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import make_env
from envs.mujoco_host import HostPhysics, host_env, host_model
from experiments.bench_pieces import loop_seconds
from fdrl_jax.config import EnvConfig


def _loop_ms(step, carry, clients: int, steps: int, repeats: int, trace: Path | None = None) -> float:
    """Median ms of one iteration of `step` over `clients` clients, looped `steps` times per call."""
    return 1e3 * loop_seconds(step, carry, clients, steps, repeats, None if trace is None else str(trace))


def env_ms(task: str, clients: int, steps: int, repeats: int, trace: Path | None) -> float:
    env = make_env(task, EnvConfig(backend="mujoco"), clients)
    key = jax.random.key(0)
    centre = env.sample_centre(key)
    step = lambda s: env.step(key, s, jnp.zeros(env.act_dim), centre)[0]
    return _loop_ms(step, env.reset(key, centre), clients, steps, repeats, trace)


def callback_ms(physics: HostPhysics, act_dim: int, clients: int, steps: int, repeats: int) -> float:
    """The pipeline's callback with the physics taken out: same shapes in and out, same vmap method."""
    m = physics.model
    shapes = (jax.ShapeDtypeStruct((2 * physics.nstate,), jnp.uint32),
              *(jax.ShapeDtypeStruct((n,), jnp.float32) for n in (m.nq, m.nv, m.nsensordata)))

    def host(bits, ctrl, mass, friction):
        batch = np.shape(bits)[:-1]
        return (np.asarray(bits), *(np.zeros(batch + s.shape, np.float32) for s in shapes[1:]))

    def step(carry):
        bits, ctrl = carry
        out = jax.pure_callback(host, shapes, bits, ctrl, jnp.float32(1), jnp.float32(1),
                                vmap_method="broadcast_all")
        return out[0], ctrl + out[1][0]  # every output feeds the next call, as the env's do

    carry = (jnp.zeros((2 * physics.nstate,), jnp.uint32), jnp.zeros((act_dim,), jnp.float32))
    return _loop_ms(step, carry, clients, steps, repeats)


def physics_ms(physics: HostPhysics, clients: int, steps: int, repeats: int) -> float:
    """HostPhysics.step from NumPy: MuJoCo C stepping every slot, through the thread pool where it is used."""
    m = physics.model
    ones = np.ones(clients)
    bits = physics.reset(np.tile(m.qpos0, (clients, 1)), np.zeros((clients, m.nv)), ones, ones)[0]
    ctrl = np.zeros((clients, m.nu), np.float32)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            bits = physics.step(bits, ctrl, ones, ones)[0]
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)) / steps


def profile(task: str, clients: int, steps: int, repeats: int, trace: Path | None) -> dict:
    env, _ = host_env(task)
    row = {"task": task, "K": clients, "device": jax.devices()[0].device_kind,
           "env_ms": env_ms(task, clients, steps, repeats, trace)}
    many, one = (HostPhysics(host_model(task), env._n_frames, threads) for threads in (None, 1))
    row["callback_ms"] = callback_ms(many, env.action_size, clients, steps, repeats)
    row["physics_ms"] = physics_ms(many, clients, steps, repeats)
    row["physics_1_thread_ms"] = physics_ms(one, clients, steps, repeats)
    row["rest_ms"] = row["env_ms"] - row["callback_ms"] - row["physics_ms"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="halfcheetah", choices=["halfcheetah", "hopper", "walker2d", "ant",
                                                                  "humanoid"])
    parser.add_argument("--batches", default="5,500", help="comma list of K (default: 5,500)")
    parser.add_argument("--steps", type=int, default=200, help="env steps per timed call (default: 200)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls (default: 5)")
    parser.add_argument("--trace", type=Path, default=None, help="folder for a jax.profiler trace per K")
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    args = parser.parse_args(argv)
    rows = []
    for k in (int(b) for b in args.batches.split(",")):
        trace = None if args.trace is None else args.trace / f"{args.task}-K{k}"
        rows.append(profile(args.task, k, args.steps, args.repeats, trace))
        r = rows[-1]
        print(f"{r['task']} K={k} on {r['device']}: env {r['env_ms']:.3f} ms/step = callback {r['callback_ms']:.3f}"
              f" + physics {r['physics_ms']:.3f} (1 thread {r['physics_1_thread_ms']:.3f}) + rest "
              f"{r['rest_ms']:.3f}", flush=True)
        if args.out is not None:
            args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
