"""Running many groups: a table's or grid's cells planned and compiled ahead in a thread pool while the
first groups run (`run_cells`), compiled only (`compile_groups`), and one configuration as a named run
(`run`). Cells and groups: experiments.cells; planning a group: experiments.planning; the life of one
group: experiments.group_run.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
from rich.console import Console

from fdrl_jax.config import Config, validate
from experiments.cells import Cell, RunError, check_controls, group_cells
from experiments.device_memory import program_bytes
from experiments.group_run import group_summaries, run_group, run_planned_group
from experiments.reuse import reuse_finished
from experiments.planning import check_fits, lower_plan, plan_to_fit, timed_compile
from experiments.run_folder import RunFolder, name_error, safe_name, same_config


def run_cells(cells: list[Cell], out_root: str | Path, compile_workers: int | None = None, *, force: bool = False,
              resume: bool = False, checkpoint_every: int = 0, progress: bool = True, tensorboard: bool = False,
              console: Console | None = None, devices: int | None = None,
              reuse: list[Path] | None = None) -> tuple[list[dict], list[RunError]]:
    """Every group in turn; a group that fails does not stop the others. Returns (summaries, errors).
    `reuse`: folders whose finished runs of a cell's configuration are copied instead of run (experiments.reuse).

    All groups are traced first and compiled ahead in a thread pool (`compile_workers`, default: the CPU
    count), so that a table of many programs compiles in parallel while the first groups already run."""
    check_controls(force, resume, tensorboard, reuse)
    console = console or Console()
    if reuse:
        if jax.process_count() > 1:  # each process would copy, and plan before the others' copies
            raise RunError(f"reuse: a job of {jax.process_count()} processes does not copy runs; copy them in "
                           "one process first (the same command without the job's flags)")
        reuse_finished(cells, out_root, reuse, console)
    kw = dict(force=force, resume=resume, checkpoint_every=checkpoint_every, progress=progress,
              tensorboard=tensorboard, console=console, devices=devices)
    summaries, errors = [], []
    planned = []
    for group in group_cells(cells):
        try:
            planned += plan_to_fit(group, out_root, console, force=force, resume=resume, devices=devices)
        except RunError as err:
            console.print(f"[red]error:[/] {err}")
            errors.append(err)
    to_compile = [p for _, p in planned if p is not None]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(len(to_compile), compile_workers or cores))
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = {id(p): pool.submit(timed_compile, lower_plan(p)) for p in to_compile}  # traced here, in turn
        for group, plan in planned:
            if plan is None:  # every cell finished
                summaries += group_summaries(group, out_root, {})
                continue
            try:
                summaries += run_planned_group(group, out_root, plan=plan, compiled=futures[id(plan)], **kw)
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
    finally:  # on Ctrl-C, compiles not started are dropped (those under way still finish before exit)
        pool.shutdown(wait=False, cancel_futures=True)
    return summaries, errors


def compile_groups(cells: list[Cell], devices: int | None = None,
                   console: Console | None = None) -> tuple[list[dict], list[RunError]]:
    """Compile each group's chunk program, one at a time, and report its compile time and device memory;
    nothing is run or written (`fdrl table/grid/run --compile-only`). A group that cannot be planned
    (e.g. a cell too large for the device) is reported and the others still compile."""
    import tempfile

    console = console or Console()
    rows, errors = [], []
    with tempfile.TemporaryDirectory() as scratch:  # plan_group checks folders; none exist here
        plans = []
        for g in group_cells(cells):
            try:
                plans += [p for _, p in plan_to_fit(g, scratch, console, force=True, devices=devices)]
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
        for plan in plans:
            group = plan.group
            t0 = time.perf_counter()
            lowered = lower_plan(plan)
            trace_s = time.perf_counter() - t0
            compiled, compile_s = timed_compile(lowered)
            nbytes = program_bytes(compiled)
            config = group[0].config
            row = {"task": config.task, "label": config.label, "cells": [c.name for c in group],
                   "runs": sum(c.config.seeds for c in group), "clients": config.clients, "trace_s": trace_s,
                   "compile_s": compile_s, "device_bytes": nbytes, "device": jax.devices()[0].device_kind}
            rows.append(row)
            mb = "?" if nbytes is None else f"{nbytes / 1e6:.1f} MB"
            console.print(f"{config.label:>12} {config.task:<14} {row['runs']} run(s) x {config.clients} clients: "
                          f"trace {trace_s:.1f} s, compile {compile_s:.1f} s, device memory {mb}", soft_wrap=True)
            try:
                check_fits(plan, compiled)
            except RunError as err:
                console.print(f"[red]error:[/] {err}")
                errors.append(err)
    return rows, errors


def _check_named_run(root: Path, name: str | None) -> None:
    """--resume of `fdrl run` continues a run that exists: a mistyped name must not start a new one."""
    if name is None:
        raise RunError("--resume needs --name, the run folder to continue")
    if not (root / safe_name(name)).is_dir():
        runs = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
        listed = f"; the runs there: {', '.join(runs[:10])}{' ...' if len(runs) > 10 else ''}" if runs else ""
        raise RunError(f"--resume: no run named {name!r} in {root}{listed}")


def _taken(folder: RunFolder, name: str, config: Config) -> bool:
    """The folder holds another run: another configuration, or another name that the disk folded into it,
    or files that no run wrote. What a run killed before its config.json leaves is this run's to redo."""
    if not folder.path.exists():
        return False
    recorded = folder.recorded_config()
    if recorded is None:
        return folder.foreign_files()
    return not same_config(recorded, config.to_dict()) or folder.recorded_name() not in (None, name)


def run(config: Config, out_root: str | Path = "runs", name: str | None = None, console: Console | None = None,
        progress: bool = True, **kw) -> dict:
    """Validate and run one configuration (all seeds batched) into `out_root/name`; returns its summary."""
    config = validate(config)
    if name is not None and (why := name_error(name)):
        raise RunError(why)
    if kw.get("resume") and not kw.get("force"):
        _check_named_run(Path(out_root), name)
    name = name or f"{time.strftime('%Y%m%d-%H%M%S')}-{config.label.lower()}-{config.task}"
    if not (kw.get("resume") or kw.get("force")):  # never overwrite another run: take the next free name
        root, i, base = Path(out_root), 1, name
        while _taken(RunFolder(root / safe_name(name)), name, config):
            name, i = f"{base}-{i}", i + 1
    return run_group([Cell(name, config)], out_root, console=console, progress=progress, **kw)[0]
