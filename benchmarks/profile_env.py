"""Where the env piece's time goes on MuJoCo C (`--env.backend mujoco`), per batch of K environments:

- `env`: the env piece as `fdrl bench --pieces` times it (DynamicEnv.step of every client, sharing one
  reset conditional as the round's clients do, looped in one jitted call with its carry donated), and
  `reset_every_step` the same with every client resetting at every step (selected where done);
- `callback`: the pipeline's host call (`envs.host_call`) of its shapes and vmap method, whose host
  function only makes its outputs: the transfers both ways and the call's own latency, no physics;
  `callback_pure` the same through `jax.pure_callback`, which wraps every argument as a JAX array;
- `callback_packed`: the same with one packed uint32 buffer each way instead of four arrays;
- `physics`: HostPhysics.step called from NumPy on K slots (MuJoCo C, in the worker processes that
  `--host-workers` gives K slots, `physics_workers` of them; no JAX), and `physics_1_thread` the same on
  one thread in this process;
- from THREADED_FROM slots up, the same without workers: `env_threads` (the env piece) and
  `physics_threads` (pools of 2, 4, 8 and the default count of threads);
- `rollout`: `mujoco.rollout` stepping the same K states in C on the pool's thread count, the Python
  loop and its GIL taken out (the floor of the physics; it carries no solver warm start between calls);
- `rest`: env - callback - physics, Brax's task code around the call and the kernels between.

All in ms per env step of the whole batch (medians of --repeats calls). `--trace DIR` also writes a
`jax.profiler` trace of the env loop (open it in TensorBoard's profile plugin or Perfetto) and prints its
busiest lines (host threads, device streams) with their top events per step. One row per K on the
console; `--out FILE` writes them as JSON.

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
from envs.host_call import host_call
from envs.host_pool import host_workers, set_host_workers
from envs.mujoco_host import host_env, host_model
from envs.mujoco_physics import THREADED_FROM, HostPhysics, state_spec
from experiments.bench_pieces import loop_seconds, trace_lines
from experiments.flag_types import workers
from fdrl_jax.config import EnvConfig
from fdrl_jax.sharding import CLIENTS


def _loop_ms(step, carry, clients: int, steps: int, repeats: int, trace: Path | None = None) -> float:
    """Median ms of one iteration of `step` over `clients` clients, looped `steps` times per call."""
    return 1e3 * loop_seconds(step, carry, clients, steps, repeats, None if trace is None else str(trace))


def env_ms(task: str, clients: int, steps: int, repeats: int, trace: Path | None = None,
           shared_reset: bool = True) -> float:
    """The env piece: every client's DynamicEnv.step, sharing one reset conditional as the round's clients
    do, or (`shared_reset=False`) each resetting at every step, selected where done."""
    env = make_env(task, EnvConfig(backend="mujoco"), clients)
    key = jax.random.key(0)
    centre = env.sample_centre(key)
    axis = CLIENTS if shared_reset else None
    step = lambda s: env.step(key, s, jnp.zeros(env.act_dim), centre, reset_axis=axis)[0]
    return _loop_ms(step, env.reset(key, centre), clients, steps, repeats, trace)


def _pure_callback(host, shapes, *args):
    return jax.pure_callback(host, shapes, *args, vmap_method="broadcast_all")


def callback_ms(physics: HostPhysics, act_dim: int, clients: int, steps: int, repeats: int,
                call=host_call) -> float:
    """The pipeline's host call with the physics taken out: same shapes in and out, same vmap method;
    `call`: the pipeline's (`envs.host_call`) or `jax.pure_callback` (`_pure_callback`)."""
    m = physics.model
    shapes = (jax.ShapeDtypeStruct((2 * physics.nstate,), jnp.uint32),
              *(jax.ShapeDtypeStruct((n,), jnp.float32) for n in (m.nq, m.nv, m.nsensordata)))

    def host(bits, ctrl, mass, friction):
        batch = np.shape(bits)[:-1]
        return (np.asarray(bits), *(np.zeros(batch + s.shape, np.float32) for s in shapes[1:]))

    def step(carry):
        bits, ctrl = carry
        out = call(host, shapes, bits, ctrl, jnp.float32(1), jnp.float32(1))
        return out[0], ctrl + out[1][0]  # every output feeds the next call, as the env's do

    carry = (jnp.zeros((2 * physics.nstate,), jnp.uint32), jnp.zeros((act_dim,), jnp.float32))
    return _loop_ms(step, carry, clients, steps, repeats)


def callback_packed_ms(physics: HostPhysics, act_dim: int, clients: int, steps: int, repeats: int) -> float:
    """`callback_ms` with one buffer each way: the inputs and the outputs bitcast to uint32 and packed, so
    that a device transfers one array each way instead of four (what a packed pipeline would cost)."""
    m = physics.model
    n_bits, size = 2 * physics.nstate, 2 * physics.nstate + m.nq + m.nv + m.nsensordata
    shape = jax.ShapeDtypeStruct((size,), jnp.uint32)
    as_bits = lambda x: jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.uint32)

    def host(packed):
        out = np.zeros(np.shape(packed)[:-1] + (size,), np.uint32)
        out[..., :n_bits] = packed[..., :n_bits]
        return (out,)

    def step(carry):
        bits, ctrl = carry
        packed = jnp.concatenate([bits, as_bits(ctrl), as_bits(jnp.ones(2))])
        out = host_call(host, (shape,), packed)[0]
        return out[:n_bits], ctrl + jax.lax.bitcast_convert_type(out[n_bits], jnp.float32)

    carry = (jnp.zeros((n_bits,), jnp.uint32), jnp.zeros((act_dim,), jnp.float32))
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


def rollout_ms(physics: HostPhysics, clients: int, steps: int, repeats: int) -> float:
    """`mujoco.rollout` of `n_frames` substeps of K slots on the pool's thread count, chained from call to
    call: the physics with no Python per environment."""
    import mujoco
    from mujoco import rollout

    m, full = physics.model, mujoco.mjtState.mjSTATE_FULLPHYSICS
    threads = 1 if clients < THREADED_FROM else physics.threads
    ones = np.ones(clients)
    exact = physics.reset(np.tile(m.qpos0, (clients, 1)), np.zeros((clients, m.nv)), ones, ones)[0]
    data = [mujoco.MjData(m) for _ in range(threads)]
    state = np.empty((clients, mujoco.mj_stateSize(m, full)))
    for i, row in enumerate(exact.view(np.float64)):
        mujoco.mj_setState(m, data[0], row, state_spec())
        mujoco.mj_getState(m, data[0], state[i], full)
    ctrl = np.zeros((clients, physics.n_frames, m.nu))
    times = []
    with rollout.Rollout(nthread=threads) as pool:
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(steps):
                state = pool.rollout(m, data, state, ctrl)[0][:, -1]
            times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times)) / steps


def profile(task: str, clients: int, steps: int, repeats: int, trace: Path | None) -> dict:
    env, _ = host_env(task)
    row = {"task": task, "K": clients, "device": jax.devices()[0].device_kind,
           "env_ms": env_ms(task, clients, steps, repeats, trace)}
    row["reset_every_step_ms"] = env_ms(task, clients, steps, repeats, shared_reset=False)
    many, one = (HostPhysics(host_model(task), env._n_frames, threads) for threads in (None, 1))
    row["callback_ms"] = callback_ms(many, env.action_size, clients, steps, repeats)
    row["callback_pure_ms"] = callback_ms(many, env.action_size, clients, steps, repeats, _pure_callback)
    row["callback_packed_ms"] = callback_packed_ms(many, env.action_size, clients, steps, repeats)
    row["physics_ms"] = physics_ms(many, clients, steps, repeats)
    row["physics_workers"] = many.workers
    with host_workers(0):  # this process alone: one thread, and from THREADED_FROM slots pools of threads
        row["physics_1_thread_ms"] = physics_ms(one, clients, steps, repeats)
        if clients >= THREADED_FROM:
            row["env_threads_ms"] = env_ms(task, clients, steps, repeats)
            row["physics_threads_ms"] = {t: physics_ms(HostPhysics(host_model(task), env._n_frames, t), clients,
                                                       steps, repeats) for t in (2, 4, 8, many.threads)}
    try:  # a MuJoCo without the Rollout class still gives the rest of the row
        row["rollout_ms"] = rollout_ms(many, clients, steps, repeats)
    except (AttributeError, TypeError, ValueError) as e:
        row["rollout_ms"], row["rollout_error"] = float("nan"), repr(e)
    many.close()
    row["rest_ms"] = row["env_ms"] - row["callback_ms"] - row["physics_ms"]
    if trace is not None:
        row["trace"] = trace_lines(str(trace), steps, top=15, device_only=False)
    return row


def summary(r: dict) -> str:
    """A row's figures, one line each."""
    lines = [f"{r['task']} K={r['K']} on {r['device']}, ms per env step of the batch:",
             f"  env piece {r['env_ms']:.3f} = callback {r['callback_ms']:.3f} + physics {r['physics_ms']:.3f} "
             f"({r['physics_workers']} worker processes) + rest {r['rest_ms']:.3f}",
             f"  every client resetting at every step {r['reset_every_step_ms']:.3f}",
             f"  callback: one packed buffer each way {r['callback_packed_ms']:.3f}, through jax.pure_callback "
             f"{r['callback_pure_ms']:.3f}",
             f"  physics on 1 thread {r['physics_1_thread_ms']:.3f}, mujoco.rollout {r['rollout_ms']:.3f}"]
    if "env_threads_ms" in r:
        pools = ", ".join(f"{t}: {ms:.3f}" for t, ms in r["physics_threads_ms"].items())
        lines.append(f"  no workers: env piece {r['env_threads_ms']:.3f}, physics by threads {pools}")
    return "\n".join(lines)


def show_trace(lines: dict, share: float = 0.05, rows: int = 8) -> None:
    """The trace's lines that hold at least `share` of the busiest one's time, and their top events."""
    busiest = max((v["ms_per_iter"] for v in lines.values()), default=0.0)
    for line, v in lines.items():
        if v["ms_per_iter"] < share * busiest:
            continue
        print(f"  -- {line}: {v['ms_per_iter']:.3f} ms, {v['events_per_iter']:.1f} events per step")
        for name, ms, n in v["top"][:rows]:
            print(f"     {ms:8.3f} ms  x{n:<5.1f} {name[:110]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="halfcheetah", choices=["halfcheetah", "hopper", "walker2d", "ant",
                                                                  "humanoid"])
    parser.add_argument("--batches", default="5,500", help="comma list of K (default: 5,500)")
    parser.add_argument("--steps", type=int, default=200, help="env steps per timed call (default: 200)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls (default: 5)")
    parser.add_argument("--trace", type=Path, default=None, help="folder for a jax.profiler trace per K")
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the rows")
    parser.add_argument("--host-workers", type=workers, default="auto",
                        help="worker processes for the physics, as fdrl run's (default: auto)")
    args = parser.parse_args(argv)
    set_host_workers(args.host_workers)
    rows = []
    for k in (int(b) for b in args.batches.split(",")):
        trace = None if args.trace is None else args.trace / f"{args.task}-K{k}"
        rows.append(profile(args.task, k, args.steps, args.repeats, trace))
        print(summary(rows[-1]), flush=True)
        if "trace" in rows[-1]:
            show_trace(rows[-1]["trace"])
        if args.out is not None:
            args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
