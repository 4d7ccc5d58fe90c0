"""`fdrl bench-envs`: environment steps per second and compile time, per task and batch size.

What is timed is what a round runs: `DynamicEnv.step` (physics, per-client parameters, time limit,
auto-reset, observation noise) vmapped over a batch of client environments, which share one reset
conditional as the unsharded round's clients do, and scanned over `steps` steps with random actions, in
one jitted call. Compile time is `lower + compile` of that call. Each figure is the median of `repeats`
timed calls after one warm-up call, the device synchronised by `block_until_ready`; the spread is
(max - min) / median over the repeats.
"""
from __future__ import annotations

import functools
import itertools
import time

import jax
import jax.numpy as jnp

import envs
from envs.host_pool import host_workers, worker_count
from fdrl_jax.config import EnvConfig
from fdrl_jax.sharding import CLIENTS
from experiments.run_folder import write_json
from experiments.timing import median_spread, timed_calls


def make_stepper(env: envs.DynamicEnv, batch: int, steps: int, shared_reset: bool = True):
    """`shared_reset=False`: every client resets on every step, selected where done (DynamicEnv.step)."""
    axis = CLIENTS if shared_reset else None
    step = jax.vmap(functools.partial(env.step, reset_axis=axis), axis_name=axis)

    def run(key, like=None):
        """`like`: the batch's states from an earlier call, whose host environments are reset in place
        (a run opens its environments once and resets them at every episode's end), not opened anew."""
        k_centre, k_reset, k_steps = jax.random.split(key, 3)
        centres = jax.vmap(env.sample_centre)(jax.random.split(k_centre, batch))
        state = jax.vmap(env.reset)(jax.random.split(k_reset, batch), centres, like)

        def body(carry, k):
            state, total = carry
            k_act, k_env = jax.random.split(k)
            actions = jax.random.uniform(k_act, (batch, env.act_dim), minval=-env.max_action, maxval=env.max_action)
            state, res = step(jax.random.split(k_env, batch), state, actions, centres)
            return (state, total + jnp.sum(res.reward)), None

        (state, total), _ = jax.lax.scan(body, (state, jnp.zeros(())), jax.random.split(k_steps, steps))
        # the final states too, as a round keeps them: with only the rewards live, XLA drops what they do
        # not read (most of a reset's MJX forward pass) and the step looks cheaper than in a round
        return total, state

    return run


def bench_env(task: str, batch: int, steps: int, repeats: int = 5, env_config: EnvConfig | None = None) -> dict:
    env_config = env_config or EnvConfig()
    backend = envs.resolve_backend(task, env_config.backend, batch) if task in envs.MUJOCO_TASKS else "jax"
    env = envs.make_env(task, env_config, batch)
    run = jax.jit(make_stepper(env, batch, steps))
    # a host task's environments are opened once, untimed, and every timed call resets them in place
    like = jax.jit(make_stepper(env, batch, 1))(jax.random.key(0))[1] if env.task.host else None
    t0 = time.perf_counter()
    compiled = run.lower(jax.random.key(0), like).compile()
    compile_s = time.perf_counter() - t0
    keys = itertools.count(1)  # a fresh key per call: the warm-up's 1, then 2, 3, ...
    try:
        median, spread = median_spread(timed_calls(lambda: compiled(jax.random.key(next(keys)), like), repeats))
    finally:
        env.release(env.host_handles(like))
    return {
        "task": task, "backend": backend,
        "batch": batch,
        "steps": steps,
        "compile_s": compile_s,
        "median_s": median,
        "spread": spread,
        "env_steps_per_s": batch * steps / median,
        "step_ms": 1e3 * median / steps,
        "device": jax.devices()[0].device_kind,
    }


def _bench_host(task: str, batch: int, steps: int, repeats: int, workers: int | str) -> dict:
    """`bench_env` of a host task with its new environments spread as `workers` says (envs.host_pool)."""
    with host_workers(workers):
        row = bench_env(task, batch, steps, repeats)
    count = worker_count(workers, batch)
    return {**row, "backend": f"host, {count} workers" if count else "host", "host_workers": count}


def main_bench(tasks: list[str], batches: list[int], steps: int, repeats: int, out: str | None,
               backends: tuple[str, ...] = ("mjx", "mujoco"), host_workers: tuple = ("auto",)) -> list[dict]:
    """Each task at each batch size, the MuJoCo tasks on each of `backends` and the host tasks with each
    of `host_workers` (`fdrl run --host-workers`), side by side."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    rows = []
    for task in tasks:
        host = envs.make_task(task).host
        for batch, variant in itertools.product(batches, host_workers if host else backends if task in
                                                envs.MUJOCO_TASKS else ["auto"]):
            if host:
                row = _bench_host(task, batch, steps, repeats, variant)
            else:
                n = steps if task in envs.MUJOCO_TASKS else steps * 10  # classic steps are ~1000x cheaper
                row = bench_env(task, batch, n, repeats, EnvConfig(backend=variant))
            rows.append(row)
            console.print(f"{task:>14} {row['backend']:>6} batch {batch:5d}: {row['env_steps_per_s']:12.0f} steps/s  "
                          f"({row['step_ms']:.3f} ms/step, spread {row['spread']:.1%})  compile {row['compile_s']:.1f} s")
            if out:
                write_json(out, rows)
    table = Table(title=f"env steps per second on {jax.devices()[0].device_kind} (jax {jax.__version__})")
    for col in ("task", "physics", "batch", "steps/s", "ms/step", "compile s"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(r["task"], r["backend"], str(r["batch"]), f"{r['env_steps_per_s']:.0f}", f"{r['step_ms']:.3f}",
                      f"{r['compile_s']:.1f}")
    console.print(table)
    return rows
