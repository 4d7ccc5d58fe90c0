"""`fdrl` command line. `fdrl run` trains one configuration (all seeds batched) and writes a run folder.

Bad input exits with status 2 and one line naming the field and what is allowed; nothing is written
before the whole configuration has been validated.
"""
from __future__ import annotations

import argparse
import sys

from fdrl_jax.config import Config, ConfigError, validate
from experiments.args import OneLineParser, add_dataclass_flags, build_dataclass


def _parser() -> OneLineParser:
    parser = OneLineParser(prog="fdrl", description="Federated deep RL with self-regulating training.")
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser, metavar="{run,bench-envs}")
    run = sub.add_parser(
        "run",
        help="train one configuration; defaults: Ours+QAvg on Pendulum, 5 clients",
        description="Train a federated group. --method takes the paper's labels (QAvg, FedAvg, ST+QAvg, AM+QAvg, "
        "Ours+QAvg) or a base method with --st/--no-st and --am/--no-am.",
    )
    add_dataclass_flags(run, Config)
    run.add_argument("--out", default="runs", help="folder that receives the run folder (default: runs)")
    run.add_argument("--name", default=None, help="run folder name (default: time-label-task)")
    run.add_argument("--no-progress", action="store_true", help="no live progress bar")
    bench = sub.add_parser(
        "bench-envs",
        help="environment steps per second and compile time per task and batch size",
        description="Times DynamicEnv.step (physics, auto-reset, per-client parameters) vmapped over a batch "
        "of environments and scanned in one jitted call; median of repeats after a warm-up.",
    )
    bench.add_argument("--tasks", type=_names, default="pendulum,cartpole,halfcheetah,hopper,walker2d,ant,humanoid",
                       help="comma list of tasks (default: the classic and MuJoCo tasks)")
    bench.add_argument("--batches", type=_positive_ints, default="5,128,2048", help="comma list (default: 5,128,2048)")
    bench.add_argument("--steps", type=_positive_ints, default="100",
                       help="steps per timed call for MuJoCo; 10x for the classic tasks (default: 100)")
    bench.add_argument("--repeats", type=_positive_ints, default="5", help="timed calls (default: 5)")
    bench.add_argument("--backend", choices=["mjx", "generalized", "positional", "spring"], default="mjx")
    bench.add_argument("--out", default=None, help="JSON file for the rows")
    return parser


def _names(text: str) -> list[str]:
    import envs

    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if not envs.is_known_task(t)]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"unknown task {bad[0] if bad else text!r}; allowed: {', '.join(sorted(envs.TASKS))}")
    return names


def _positive_ints(text: str) -> list[int]:
    try:
        values = [int(t) for t in text.split(",")]
    except ValueError:
        values = []
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers separated by commas, got {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = vars(parser.parse_args(argv))
    command = args.pop("command")
    if command is None:
        parser.print_help()
        return 2
    if command == "bench-envs":
        from envs import TaskUnavailable
        from experiments.bench_envs import main_bench

        try:
            main_bench(args["tasks"], args["batches"], args["steps"][0], args["repeats"][0], args["out"], args["backend"])
        except TaskUnavailable as err:
            sys.stderr.write(f"fdrl bench-envs: error: {err}\n")
            return 2
        return 0
    out, name, no_progress = args.pop("out"), args.pop("name"), args.pop("no_progress")
    try:
        config = validate(build_dataclass(Config, args))
    except ConfigError as err:
        sys.stderr.write(f"fdrl run: error: {err}\n")
        return 2
    from experiments.runner import run  # heavy imports only after the arguments are known to be good

    from envs import TaskUnavailable

    try:
        run(config, out, name, progress=not no_progress)
    except TaskUnavailable as err:
        sys.stderr.write(f"fdrl run: error: {err}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("fdrl run: interrupted; the rounds finished so far are in metrics.jsonl\n")
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
