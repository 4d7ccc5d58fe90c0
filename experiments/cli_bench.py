"""`fdrl bench` and `fdrl bench-envs`: their flags and what they run (experiments/bench.py,
experiments/bench_envs.py), each failure one line; and the flags that they share with `fdrl run`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Callable

from fdrl_jax.config import Config, ConfigError, validate
from experiments import flag_types as ft


def add_host_workers(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host-workers", type=ft.workers, default="auto", metavar="N",
                   help="worker processes stepping the host tasks' environments (Box2D, gym:<id>) and MuJoCo C's "
                   "physics (--env.backend mujoco): 0 steps them in this process, the same results either way "
                   "(default: auto, workers for 16 or more environments a step where cores are spare)")


def add_bench(sub) -> None:
    """`fdrl bench`: the learner's client-updates/s."""
    learner = sub.add_parser("bench", help="client-updates/s, compile time and memory of the learner",
                             description="Times the clients' local phase (env step + full update, incl. AM and "
                             "masks) for each client count and number of batched seeds; see experiments/bench.py.")
    learner.add_argument("--task", default="pendulum", help="any task of fdrl run (default: pendulum)")
    learner.add_argument("--method", default="Ours+QAvg", help="a label of fdrl run (default: Ours+QAvg)")
    learner.add_argument("--clients", type=ft.positive_ints, default="5,50,500", help="comma list (default: 5,50,500)")
    learner.add_argument("--seeds", type=ft.positive_ints, default="1", help="comma list of batched seeds (default: 1)")
    learner.add_argument("--steps", type=ft.positive_int, default=100, help="local steps per timed call (default: 100)")
    learner.add_argument("--repeats", type=ft.positive_int, default=5, help="timed calls (default: 5)")
    learner.add_argument("--hidden", type=ft.positive_int, default=256, help="network width (default: 256)")
    learner.add_argument("--batch-size", type=ft.positive_int, default=256, help="minibatch (default: 256)")
    learner.add_argument("--update-order", default="insert-first", metavar="ORDER",
                         help="TD3's order of storing a step and sampling its update: insert-first (default) or "
                         "sample-first, which steps host physics (MuJoCo C) beside the update")
    add_host_workers(learner)
    learner.add_argument("--plain", action="store_true", help="also time plain TD3 (no ST, no AM), side by side")
    learner.add_argument("--backend", type=ft.backends, default="auto",
                         help="comma list of physics engines of the MuJoCo tasks, timed side by side "
                         "(auto, mjx, mujoco, ...; default: auto, the faster for each batch)")
    learner.add_argument("--peer", type=ft.non_negative_int, default=0, metavar="N",
                         help="also time stable-baselines3's TD3, N agents one after another (the bench extra)")
    learner.add_argument("--peer-steps", type=ft.positive_int, default=1000,
                         help="timed steps per SB3 agent (default: 1000)")
    learner.add_argument("--devices", type=ft.positive_ints, default=None,
                         help="comma list: also time the sharded code path over that many devices")
    learner.add_argument("--pieces", type=ft.positive_ints, default=None, metavar="K",
                         help="comma list of client counts at which to also time each piece of the update "
                         "alone: where the time goes (experiments/bench_pieces.py)")
    learner.add_argument("--out", type=ft.json_file, default=None, help="JSON file for the rows")


def add_bench_envs(sub) -> None:
    """`fdrl bench-envs`: the environments' steps/s."""
    bench = sub.add_parser(
        "bench-envs",
        help="environment steps per second and compile time per task and batch size",
        description="Times DynamicEnv.step (physics, auto-reset, per-client parameters) vmapped over a batch "
        "of environments and scanned in one jitted call; median of repeats after a warm-up.",
    )
    bench.add_argument("--tasks", type=ft.task_names,
                       default="pendulum,cartpole,halfcheetah,hopper,walker2d,ant,humanoid",
                       help="comma list of tasks (default: the classic and MuJoCo tasks)")
    bench.add_argument("--host-workers", type=ft.workers_list, default="auto", metavar="N,...",
                       help="comma list: the host tasks' environments stepped with each number of worker "
                       "processes (fdrl run --host-workers), side by side (default: auto)")
    bench.add_argument("--batches", type=ft.positive_ints, default="5,128,2048",
                       help="comma list (default: 5,128,2048)")
    bench.add_argument("--steps", type=ft.positive_int, default=100,
                       help="steps per timed call for MuJoCo; 10x for the classic tasks (default: 100)")
    bench.add_argument("--repeats", type=ft.positive_int, default=5, help="timed calls (default: 5)")
    bench.add_argument("--backend", type=ft.backends, default="mjx,mujoco",
                       help="comma list of physics engines of the MuJoCo tasks, timed side by side (default: "
                       "mjx,mujoco; also generalized, positional, spring)")
    bench.add_argument("--out", type=ft.json_file, default=None, help="JSON file for the rows")


def bench_envs(args: dict) -> int:
    from envs import TaskUnavailable
    from experiments.bench_envs import main_bench

    return _bench("fdrl bench-envs", args["out"], (TaskUnavailable,), lambda: main_bench(
        args["tasks"], args["batches"], args["steps"], args["repeats"], args["out"], args["backend"],
        args["host_workers"]))


def bench_learner(args: dict) -> int:
    from fdrl_jax.config import EnvConfig, TD3Config

    try:
        config = validate(Config(task=args["task"], method=args["method"], env=EnvConfig(backend=args["backend"][0]),
                                 td3=TD3Config(hidden=args["hidden"], batch_size=args["batch_size"],
                                               update_order=args["update_order"])))
    except ConfigError as err:
        sys.stderr.write(f"fdrl bench: error: {err}\n")
        return 2
    from envs import TaskUnavailable
    from envs.host_pool import host_workers
    from experiments.bench import main_bench
    from experiments.bench_sb3 import PeerUnavailable
    from fdrl_jax.sharding import ShardingError

    def measure():
        with host_workers(args["host_workers"]):
            return main_bench(config, args["clients"], args["seeds"], args["steps"], args["repeats"], args["plain"],
                              args["out"], args["peer"], args["peer_steps"], args["devices"], args["pieces"],
                              args["backend"])

    return _bench("fdrl bench", args["out"], (TaskUnavailable, PeerUnavailable, ShardingError, ConfigError), measure)


def os_error(err: OSError) -> str:
    return f"{err.filename}: {err.strerror}" if err.filename and err.strerror else str(err)


def _bench(prog: str, out: str | None, refused: tuple[type[Exception], ...], measure: Callable[[], Any]) -> int:
    """Run a benchmark: an error of `refused` (a task or peer not available here, ...) is one line and
    status 2; so are Ctrl-C (130), a failed write and a host worker that ended or failed (3), which say
    where the rows measured before it are (`out` is rewritten whole after each row, by rename)."""
    from envs.host_pool import worker_failure

    kept = lambda: f"; the rows measured before it are in {out}" if out and Path(out).exists() else ""
    try:
        measure()
    except refused as err:
        sys.stderr.write(f"{prog}: error: {err}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted{kept()}\n")
        return 130
    except OSError as err:
        sys.stderr.write(f"{prog}: error: {os_error(err)}{kept()}\n")
        return 2
    except Exception as err:  # a host worker that ended or failed: XLA's error holds its line
        if (why := worker_failure(err)) is None:
            raise
        sys.stderr.write(f"{prog}: error: {why}{kept()}\n")
        return 3
    return 0
