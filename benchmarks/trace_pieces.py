"""Where the device time of one client-update goes, kernel by kernel.

    python benchmarks/trace_pieces.py [--task pendulum] [--clients 500] [--out trace.json]

Traces (jax.profiler) the critic, actor and AM pieces of experiments/roofline.py and the full local step
that `fdrl bench` times, each vmapped over K clients, and prints for each the device's kernels by total
time: ms per iteration and launches per iteration. It first times batched matmuls of the networks' shape
at each matmul precision, to show what the card reaches on these GEMMs alone. Meant for a GPU; on CPU the
host threads' ops are listed instead.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time

import jax
import jax.numpy as jnp

import envs
from experiments.bench_pieces import piece_loop, trace_lines
from experiments.roofline import update_pieces
from experiments.timing import median_spread, timed_calls
from fdrl_jax.config import Config, validate
from fdrl_jax.program import make_program

PRECISIONS = ("default", "tensorfloat32", "float32", "bfloat16")


def matmul_rate(shape_a: tuple, shape_b: tuple, reps: int = 20) -> float:
    """TFLOP/s of `reps` chained matmuls a @ b in one jitted call (median of 3)."""
    a = jax.random.normal(jax.random.key(0), shape_a)
    b = jax.random.normal(jax.random.key(1), shape_b)
    f = jax.jit(lambda a, b: jax.lax.fori_loop(0, reps, lambda _, c: (c @ b) * 1e-2, a))
    seconds = median_spread(timed_calls(lambda: f(a, b), 3))[0] / reps
    rows = 1
    for d in shape_a[:-1]:
        rows *= d
    return 2 * rows * shape_a[-1] * shape_b[-1] / seconds / 1e12


def kernel_table(compiled, arg, iters: int) -> tuple[float, dict]:
    """(wall seconds per iteration, per trace line: total ms and the top kernels) of one traced call."""
    arg = compiled(arg)  # warm-up; the carry is donated and threaded through
    jax.block_until_ready(arg)
    t = time.perf_counter()
    arg = compiled(arg)
    jax.block_until_ready(arg)
    wall = (time.perf_counter() - t) / iters
    folder = tempfile.mkdtemp()
    with jax.profiler.trace(folder):
        jax.block_until_ready(compiled(arg))
    lines = trace_lines(folder, iters)
    return wall, lines


def show(name: str, wall: float, lines: dict, rows: int = 25) -> None:
    print(f"== {name}: {wall * 1e3:.3f} ms per iteration (wall)", flush=True)
    for line, v in lines.items():
        print(f"  -- {line}: {v['ms_per_iter']:.3f} ms and {v['events_per_iter']:.0f} events per iteration")
        for kernel, ms, n in v["top"][:rows]:
            print(f"     {ms:8.3f} ms  x{n:<6.1f} {kernel}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pendulum")
    parser.add_argument("--clients", type=int, default=500)
    parser.add_argument("--iters", type=int, default=10, help="iterations per traced call (local steps)")
    parser.add_argument("--out", default=None, help="write every line's kernels here (JSON)")
    args = parser.parse_args()
    k = args.clients
    result = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "task": args.task, "clients": k}

    config = validate(Config(task=args.task))
    h = config.td3.hidden
    result["matmul_TFLOP_s"] = {}
    for precision in PRECISIONS:
        with jax.default_matmul_precision(None if precision == "default" else precision):
            rates = {f"batched {k} x ({config.td3.batch_size} x {h} @ {h} x {h})":
                     matmul_rate((k, config.td3.batch_size, h), (k, h, h))}
            if jax.default_backend() == "gpu":  # a large GEMM as the card's reference (minutes on a CPU)
                rates["8192^3"] = matmul_rate((8192, 8192), (8192, 8192), reps=5)
        result["matmul_TFLOP_s"][precision] = rates
        print(f"matmul TFLOP/s, precision {precision}: " + ", ".join(f"{n}: {r:.1f}" for n, r in rates.items()),
              flush=True)

    env = envs.make_env(config.task, config.env)
    pieces = update_pieces(config, env)
    traces = {}
    for name in ("critic", "actor", "aux"):
        if name not in pieces:
            continue
        step, carry, _ = pieces[name]
        wall, lines = kernel_table(*piece_loop(step, carry, k, args.iters), args.iters)
        traces[name] = {"wall_ms_per_iter": wall * 1e3, "lines": lines}
        show(name, wall, lines)

    # the full local step, as `fdrl bench` times it: past the warm-up, K clients of one run
    program = make_program(config.replace(clients=k, seeds=1, rounds=1, local_steps=args.iters), env)
    t0 = jnp.int32(program.config.td3.warmup_steps)
    local = lambda cs: program.local(cs, t0)[0]
    state = program.init(*program.init_args).clients
    wall, lines = kernel_table(jax.jit(local, donate_argnums=0).lower(state).compile(), state, args.iters)
    traces["full_step"] = {"wall_ms_per_iter": wall * 1e3, "lines": lines}
    show("full step", wall, lines)
    result["traces"] = traces
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
