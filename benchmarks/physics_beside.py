"""Whether the physics step beside the update (`--td3.update-order sample-first`), on any machine: MuJoCo C's
host step made to take DELAY ms longer (a sleep, which releases the GIL as `mj_step` does), then `fdrl bench`
of both update orders, alternated.

    python benchmarks/physics_beside.py [--delay-ms 50] [--task halfcheetah] [--clients 5] [--hidden 256]

With the physics in series (insert-first) a step takes the update's time plus DELAY; beside the update
(sample-first) it takes the longer of the two plus the calls' hand-offs. Choose DELAY near the update's time
on this machine: on a CPU the update and the physics share cores, so MuJoCo's own step (fractions of a ms) is
too short to show the difference, which a GPU, whose card runs the update while the host steps, is for.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time

import envs.mujoco_physics as mujoco_physics


def delayed(seconds: float) -> None:
    """MuJoCo C's host step, `seconds` longer."""
    step = mujoco_physics.HostPhysics.step

    def slow(self, *args):
        time.sleep(seconds)
        return step(self, *args)

    mujoco_physics.HostPhysics.step = slow


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--delay-ms", type=float, default=50.0, help="added to each host step (default: 50)")
    p.add_argument("--task", default="halfcheetah")
    p.add_argument("--clients", default="5")
    p.add_argument("--hidden", default="256")
    p.add_argument("--steps", default="20", help="local steps per timed call (default: 20)")
    p.add_argument("--rounds", type=int, default=2, help="alternations of the two orders (default: 2)")
    p.add_argument("--one", metavar="ORDER", help=argparse.SUPPRESS)  # a child process: time this order
    args = p.parse_args()
    bench = ["bench", "--task", args.task, "--clients", args.clients, "--steps", args.steps, "--repeats", "3",
             "--backend", "mujoco", "--hidden", args.hidden, "--batch-size", "256"]
    if args.one:
        delayed(args.delay_ms / 1000)
        from experiments.cli import main as fdrl

        return fdrl([*bench, "--update-order", args.one])
    for i in range(args.rounds):  # each order in a process of its own: a fresh compile, the same load
        for order in ("insert-first", "sample-first"):
            print(f"== {order}, delay {args.delay_ms:g} ms ({i + 1}/{args.rounds})", flush=True)
            child = [sys.executable, __file__, *sys.argv[1:], "--one", order]
            if subprocess.run(child).returncode:
                return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
