"""`fdrl` command line. `fdrl run` trains one configuration (all seeds batched) and writes a run folder.

Bad input exits with status 2 and one line naming the field and what is allowed; nothing is written
before the whole configuration has been validated.
"""
from __future__ import annotations

import sys

from fdrl_jax.config import Config, ConfigError, validate
from experiments.args import OneLineParser, add_dataclass_flags, build_dataclass


def _parser() -> OneLineParser:
    parser = OneLineParser(prog="fdrl", description="Federated deep RL with self-regulating training.")
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser, metavar="{run}")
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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = vars(parser.parse_args(argv))
    command = args.pop("command")
    if command is None:
        parser.print_help()
        return 2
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
