"""`fdrl` command line.

`fdrl run` trains one configuration (all seeds batched); `fdrl table N` runs a paper table and `fdrl grid
FILE` a TOML grid (cells sharing a compiled program batched); `fdrl report FOLDER` writes tables and plots;
`fdrl bench-envs` times the environments. Bad input exits with status 2 and one line naming the field and
what is allowed; nothing is written before the whole configuration has been validated.
"""
from __future__ import annotations

import argparse
import functools
import signal
import sys
from pathlib import Path

from fdrl_jax.config import Config, ConfigError, validate
from fdrl_jax.flags import OneLineParser, add_dataclass_flags, build_dataclass
from experiments import flag_types as ft
from experiments.cli_bench import (add_bench, add_bench_envs, add_host_workers, bench_envs, bench_learner,
                                    os_error)


def _run_control(p: argparse.ArgumentParser, out_default: str) -> None:
    # the default is checked in main, once --compile-only (which writes nothing) is known
    p.add_argument("--out", type=ft.folder, default=None, help=f"folder of the run folders (default: {out_default})")
    p.add_argument("--no-progress", action="store_true", help="no live progress bar; one line per chunk")
    restart = p.add_mutually_exclusive_group()  # together they would both keep and delete the checkpoints
    restart.add_argument("--force", action="store_true", help="rerun finished cells and start unfinished ones over")
    restart.add_argument("--resume", action="store_true", help="continue unfinished cells from their last checkpoint")
    p.add_argument("--checkpoint-every", type=ft.non_negative_int, default=0, metavar="ROUNDS",
                   help="save the whole round state every ROUNDS rounds (default 0: only on Ctrl-C)")
    p.add_argument("--tensorboard", action="store_true", help="also write TensorBoard event files (tensorboardX)")
    p.add_argument("--compile-only", action="store_true",
                   help="compile each program and print its compile time and device memory; run and write nothing")
    p.add_argument("--devices", type=ft.positive_int, default=None, metavar="N",
                   help="shard the clients over N devices (default: all of them when there are several)")
    add_host_workers(p)
    p.add_argument("--coordinator", type=ft.address, default=None, metavar="HOST:PORT",
                   help="multi-host: process 0's address (else JAX_COORDINATOR_ADDRESS, or the cluster's own)")
    p.add_argument("--num-processes", type=ft.positive_int, default=None, help="multi-host: number of processes")
    p.add_argument("--process-id", type=ft.non_negative_int, default=None, help="multi-host: this process's index")
    p.add_argument("--coordinator-timeout", type=ft.positive_int, default=300, metavar="SECONDS",
                   help="multi-host: how long a process waits for the coordinator (default: 300)")


def _distributed(coordinator: str | None, num_processes: int | None, process_id: int | None, timeout_s: int) -> None:
    """jax.distributed.initialize from the flags, else from JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
    JAX_PROCESS_ID; nothing when neither names a coordinator (one process). Every value is checked before
    JAX is asked; a coordinator or peer that does not come within `timeout_s` is one line (rendezvous.py)."""
    coordinator = coordinator or ft.env_value("JAX_COORDINATOR_ADDRESS", ft.address)
    num_processes = num_processes or ft.env_value("JAX_NUM_PROCESSES", ft.positive_int)
    process_id = process_id if process_id is not None else ft.env_value("JAX_PROCESS_ID", ft.non_negative_int)
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise ConfigError("coordinator", "--num-processes and --process-id need --coordinator HOST:PORT (as "
                              "flags or as JAX_NUM_PROCESSES, JAX_PROCESS_ID and JAX_COORDINATOR_ADDRESS)")
        return
    if num_processes is None or process_id is None:
        raise ConfigError("coordinator",
                          "needs --num-processes and --process-id (or JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    if not 0 <= process_id < num_processes:
        raise ConfigError("process_id", f"got {process_id}; must be in [0, {num_processes})")
    from experiments.rendezvous import RendezvousError, meet

    try:
        meet(coordinator, num_processes, process_id, timeout_s)
    except RendezvousError as err:
        raise ConfigError("coordinator", str(err)) from None
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU backend only: collectives across processes
    jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=timeout_s)


@functools.cache  # built once a process: parsing reads it and changes nothing in it
def _parser() -> OneLineParser:
    parser = OneLineParser(prog="fdrl", description="Federated deep RL with self-regulating training.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", parser_class=OneLineParser,
                                metavar="{run,table,grid,report,bench,bench-envs}")
    for add in (_add_run, _add_table, _add_grid, _add_report, add_bench, add_bench_envs):
        add(sub)
    parser.commands = sub.choices  # main: an unknown flag is reported by its command's parser
    return parser


def _add_run(sub) -> None:
    """`fdrl run`: every field of Config as a flag, the run controls, --name."""
    run = sub.add_parser(
        "run",
        help="train one configuration; defaults: Ours+QAvg on Pendulum, 5 clients",
        description="Train a federated group. --method takes the paper's labels (QAvg, FedAvg, ST+QAvg, AM+QAvg, "
        "Ours+QAvg) or a base method with --st/--no-st and --am/--no-am.",
    )
    add_dataclass_flags(run, Config)
    _run_control(run, "runs")
    run.add_argument("--name", default=None, help="run folder name (default: time-label-task; give one to --resume)")


def _add_table(sub) -> None:
    """`fdrl table N`: one of the paper's tables."""
    table = sub.add_parser("table", help="run one of the paper's tables (5 seeds a cell, batched where possible)",
                           description="Tables: 1 MuJoCo x psi, 2 Gym tasks, 3 ST/AM ablation, 4 sparsity, 5 clients.")
    table.add_argument("number", type=int, help="1, 2, 3, 4 or 5")
    table.add_argument("--scale", type=float, default=1.0,
                       help="multiply rounds by this, in (0, 1]; the warm-up shrinks only past a tenth of the run")
    table.add_argument("--only", type=ft.patterns, default=None,
                       help="comma list of cell-name patterns (substring or glob), e.g. pendulum,*ours+sccd*")
    table.add_argument("--seeds", type=ft.positive_int, default=5, help="seeds per cell (default: 5)")
    table.add_argument("--report", action="store_true", help="write the report when the table is done")
    _run_control(table, "runs/tableN")
    _add_reuse(table)


def _add_grid(sub) -> None:
    """`fdrl grid FILE`: the cells of a TOML grid."""
    grid = sub.add_parser("grid", help="run the cells of a TOML grid file", description="See experiments/grid.py.")
    grid.add_argument("file", help="the grid's TOML file")
    grid.add_argument("--only", type=ft.patterns, default=None, help="comma list of cell-name patterns")
    grid.add_argument("--report", action="store_true", help="write the report when the grid is done")
    _run_control(grid, "runs/<the grid file's name without .toml>")
    _add_reuse(grid)


def _add_reuse(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reuse", type=ft.runs_folders, default=None, metavar="FOLDERS",
                   help="comma list of folders of runs: a cell of the same configuration as a finished run "
                        "there gets a copy of it instead of a run (Table 4's 50%% sparsity is Table 2's Ours+X)")


def _add_report(sub) -> None:
    """`fdrl report FOLDER...`."""
    report = sub.add_parser("report", help="tables (Markdown, CSV), paired comparisons and learning curves of "
                                           "one or more folders of runs, merged")
    report.add_argument("folder", nargs="+", help="folders that hold run folders (e.g. the --out of fdrl run)")
    report.add_argument("--out", type=ft.folder, default=None,
                        help="where to write (default: the folder itself; required with several folders)")
    report.add_argument("--iqm", action="store_true", help="add the IQM over seeds with 95%% bootstrap intervals")
    report.add_argument("--no-plots", action="store_true")


@functools.cache
def _version() -> str:
    """fdrl_jax's version and those of the packages its numbers depend on (read from the installed
    metadata: nothing is imported)."""
    from importlib.metadata import PackageNotFoundError, version

    from fdrl_jax import __version__

    def installed(name: str) -> str:
        try:
            return f"{name} {version(name)}"
        except PackageNotFoundError:
            return f"{name} not installed"

    return f"fdrl_jax {__version__} ({', '.join(map(installed, ('jax', 'flax', 'optax', 'brax', 'mujoco-mjx')))})"


# the flags of `fdrl run`, `table` and `grid` that say how to run, not what
_CONTROL = ("no_progress", "force", "resume", "checkpoint_every", "tensorboard", "devices", "host_workers",
            "coordinator", "num_processes", "process_id", "coordinator_timeout", "compile_only", "reuse")


def run_config(argv: list[str]) -> Config:
    """The validated Config that `fdrl run ARGV` runs (ConfigError on a bad value, as the command)."""
    args = vars(_parser().parse_args(["run", *argv]))
    for key in (*_CONTROL, "command", "out", "name"):
        args.pop(key, None)
    return validate(build_dataclass(Config, args))


def main(argv: list[str] | None = None) -> int:
    """`fdrl ARGV`: the exit status. A device out of memory anywhere (also while JAX starts, as when several
    processes preallocate one GPU) is one line; the places that know what to change say more first."""
    try:
        return _main(argv)
    except Exception as err:
        if not _is_out_of_memory(err):
            raise
        command = next((a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("-")), "")
        why = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        sys.stderr.write(f"fdrl {command}: error: the device ran out of memory ({why}); with several processes "
                         "on one GPU, set XLA_PYTHON_CLIENT_MEM_FRACTION to less than 1/N each, or "
                         "XLA_PYTHON_CLIENT_PREALLOCATE=false\n")
        return 2


def _is_out_of_memory(err: Exception) -> bool:
    """Wider than device_memory.out_of_memory (a JaxRuntimeError during a run): JAX's start-up and the host
    raise other types."""
    text = str(err)
    return isinstance(err, MemoryError) or "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def _main(argv: list[str] | None) -> int:
    parser = _parser()
    namespace, unknown = parser.parse_known_args(argv)
    args = vars(namespace)
    command = args.pop("command")
    if unknown:  # "fdrl run: error: ...", as the command's other flag errors are, not "fdrl: error: ..."
        parser.commands.get(command, parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    if command is None:
        parser.print_help()
        return 2
    if command in ("bench", "bench-envs") and (why := ft.platform_error()):
        parser.commands[command].error(f"JAX_PLATFORMS: {why}")
    if command == "bench-envs":
        return bench_envs(args)
    if command == "bench":
        return bench_learner(args)
    if command == "report":
        return _report(args["folder"], args["out"], args["iqm"], not args["no_plots"])
    control = {k: args.pop(k, None) for k in _CONTROL}  # `fdrl run` has no --reuse
    out, prog = args.pop("out"), f"fdrl {command}"
    try:
        name, config, cells, out = _what_to_run(command, args, out)
        if not control["compile_only"]:
            try:
                ft.folder(out)  # the default, when no --out was given (an explicit one was checked by argparse)
            except argparse.ArgumentTypeError as err:
                raise ConfigError("out", str(err)) from None
    except ConfigError as err:
        sys.stderr.write(f"{prog}: error: {err}\n")
        return 2
    return _run(prog, control, name, config, cells, out, bool(args.get("report")))


def _what_to_run(command: str, args: dict, out: str | None) -> tuple[str | None, Config | None, list | None, str]:
    """(run name, config) of `fdrl run`, or the cells of a table or grid; and the output folder."""
    if command == "run":
        name = args.pop("name")
        return name, validate(build_dataclass(Config, args)), None, out or "runs"
    if command == "table":
        from experiments.presets import table_cells

        cells = table_cells(args["number"], scale=args["scale"], seeds=args["seeds"], only=args["only"])
        return None, None, cells, out or f"runs/table{args['number']}"
    from experiments.grid import load_grid
    from experiments.presets import matches

    cells = [c for c in load_grid(args["file"]) if matches(c.name, args["only"])]
    if not cells:
        raise ConfigError("only", f"no cell of {args['file']} matches {','.join(args['only'])!r}")
    return None, None, cells, out or f"runs/{Path(args['file']).stem}"


def _run(prog: str, control: dict, name: str | None, config: Config | None, cells: list | None, out: str,
         report: bool) -> int:
    """Run (or with --compile-only, compile) what was asked, then with `report` report the cells that ran;
    a refusal or a failed run is one line."""
    # heavy imports only after the arguments are known to be good
    from envs import TaskUnavailable
    from envs.host_pool import host_workers
    from experiments.cells import Cell, Interrupted, RunError
    from experiments.runner import compile_groups, run, run_cells
    from fdrl_jax import compile_cache

    kw = dict(progress=not control["no_progress"], force=control["force"], resume=control["resume"],
              checkpoint_every=control["checkpoint_every"], tensorboard=control["tensorboard"],
              devices=control["devices"])
    try:
        if not control["compile_only"]:  # which times compiling, as `fdrl bench` does: no cache for either
            compile_cache.use()
        _distributed(control["coordinator"], control["num_processes"], control["process_id"],
                     control["coordinator_timeout"])
        if why := ft.platform_error():
            raise ConfigError("JAX_PLATFORMS", why)
        with host_workers(control["host_workers"]):
            if control["compile_only"]:
                _, errors = compile_groups(cells or [Cell(name or "run", config)], control["devices"])
                return max((e.code for e in errors), default=0)
            if cells is None:
                run(config, out, name, **kw)
                return 0
            _, errors = run_cells(cells, out, reuse=control["reuse"], **kw)
    except (TaskUnavailable, RunError, ConfigError) as err:
        sys.stderr.write(f"{prog}: error: {err}\n")
        return getattr(err, "code", 2)
    except OSError as err:  # a full disk, a folder made read-only mid-run: what was written before stays
        sys.stderr.write(f"{prog}: error: {os_error(err)}\n")
        return 2
    except Interrupted as err:
        sys.stderr.write(f"{prog}: {'SIGTERM: ' if err.signum == signal.SIGTERM else ''}{err}\n")
        return 128 + err.signum  # 130 for Ctrl-C, 143 for SIGTERM, as the shell reports them
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted; the rounds finished so far are in metrics.jsonl\n")
        return 130
    if report:  # also after a failed group: the report holds the cells that finished
        _report(out, None, False, True)
    return max((e.code for e in errors), default=0)


def _report(folder, out, iqm, plots) -> int:
    from experiments.report import ReportError, write_report

    try:
        paths = write_report(folder, out, with_iqm=iqm, plots=plots)
    except ReportError as err:
        sys.stderr.write(f"fdrl report: error: {err}\n")
        return 2
    for p in paths:
        print(p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
