"""The life of one run group: its start (state, config.json, records), its jitted chunks of rounds, their
rows and checkpoints, and its finish (summaries). Side effects live here.

Each chunk of rounds is one jitted call, compiled once per group. A non-finite loss stops its group with
a message naming cell, seed, client and round; Ctrl-C or SIGTERM finishes the chunk in flight, writes
its rows, checkpoints and exits.
"""
from __future__ import annotations

import contextlib
import dataclasses
import shutil
import signal
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np
from jax.experimental import multihost_utils
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from envs.host_pool import WorkerFailure, worker_failure
from fdrl_jax import sharding
from fdrl_jax.config import Config, local_steps
from experiments.cells import Cell, Interrupted, RunError, check_controls, stop_requests
from experiments.checkpoint import Checkpoints
from experiments.device_memory import on_out_of_memory
from experiments.folder_lock import locked
from experiments.metrics_writer import CellRecord
from experiments.planning import Plan, check_fits, lower_plan, plan_devices, plan_to_fit, timed_compile
from experiments.restore import initial_state
from experiments.round_rows import first_non_finite, round_record, run_meta
from experiments.run_folder import RunFolder, safe_name


def run_group(group: list[Cell], out_root: str | Path, *, force: bool = False, resume: bool = False,
              checkpoint_every: int = 0, progress: bool = True, tensorboard: bool = False,
              console: Console | None = None, on_chunk: Callable[[int], None] | None = None,
              devices: int | None = None) -> list[dict]:
    """Run the cells of one group (see `group_cells`) batched; returns their summaries (finished cells'
    existing summaries included). `on_chunk(rounds_done)` is called as each chunk's results arrive; a
    KeyboardInterrupt raised there is handled as Ctrl-C is (tests use it to interrupt at a given round)."""
    check_controls(force, resume, tensorboard)
    return run_planned_group(group, out_root, force=force, resume=resume, checkpoint_every=checkpoint_every,
                             progress=progress, tensorboard=tensorboard, console=console or Console(),
                             on_chunk=on_chunk, devices=devices)


def run_planned_group(group: list[Cell], out_root: str | Path, *, force: bool, resume: bool, checkpoint_every: int,
                      progress: bool, tensorboard: bool, console: Console,
                      on_chunk: Callable[[int], None] | None = None, plan: Plan | None = None,
                      compiled: Future | None = None, devices: int | None = None) -> list[dict]:
    """`run_group` once its controls are checked. `plan`/`compiled`: the group's plan and a future of its
    `timed_compile`, when made ahead (run_cells)."""
    if plan is None:
        parts = plan_to_fit(group, out_root, console, force=force, resume=resume, devices=devices)
        if len(parts) > 1:  # too large for the device together: each part on its own
            kw = dict(force=force, resume=resume, checkpoint_every=checkpoint_every, progress=progress,
                      tensorboard=tensorboard, console=console, on_chunk=on_chunk, devices=devices)
            return [s for part, p in parts for s in run_planned_group(part, out_root, plan=p, **kw)]
        plan = parts[0][1]
    if plan is None:
        return group_summaries(group, out_root, {})
    _announce(plan, out_root, console)
    t_start = time.perf_counter()
    compiled, compile_s = compiled.result() if compiled is not None else timed_compile(lower_plan(plan))
    check_fits(plan, compiled)  # before any state is made or folder written to
    # what is opened from here (folder locks, checkpoint managers, logs, writers) is closed on leaving this
    # block, whichever step fails: a resume that cannot read, an initial state too large for the device, a full disk
    with contextlib.ExitStack() as opened:
        _claim(plan.todo, force, opened)
        if force and not resume:  # started over: a later --resume must not find the old run's checkpoints
            _drop_checkpoints(plan.todo)
        session = _start(plan, compiled, group, opened, bool(checkpoint_every or resume), resume, tensorboard,
                         console)
        stopped = _run_chunks(session, checkpoint_every, progress, on_chunk)
    summaries = _finish(session, group, out_root, time.perf_counter() - t_start, compile_s)
    if stopped is not None:  # the run is whole; what was asked to stop is whatever would come after it
        raise Interrupted(f"stopped in the last round of {session.plan.names}, which is finished and summarised; "
                          "cells not yet run are not started (continue with --resume)", stopped)
    return summaries


def group_summaries(group: list[Cell], out_root: str | Path, fresh: dict[str, dict]) -> list[dict]:
    """The group's summaries in its order: those just made, and the finished cells' from their folders."""
    return [fresh.get(c.name) or RunFolder(Path(out_root) / safe_name(c.name)).summary() for c in group]


def _announce(plan: Plan, out_root: str | Path, console: Console) -> None:
    config, seeds = plan.todo[0][0].config, sum(c.config.seeds for c, _ in plan.todo)
    console.print(f"[bold]{config.label}[/] on {config.task}: {config.clients} clients × {seeds} run(s) "
                  f"({plan.names}), {config.rounds} rounds × {local_steps(config)} "
                  f"steps → {out_root}")


def _claim(todo: list[tuple[Cell, RunFolder]], force: bool, opened: contextlib.ExitStack) -> None:
    """Lock each cell's folder for this group (folder_lock), then check that no other process finished
    it while this one planned and compiled. A job of several processes shares its folders, so it does
    not lock them."""
    if jax.process_count() > 1:
        return
    for c, f in todo:
        opened.enter_context(locked(f.path))
        if not force and f.finished(c.config.to_dict()):
            raise RunError(f"{f.path}: another fdrl process finished this run while this one was starting it; "
                           "the same command again skips it")


def _drop_checkpoints(todo: list[tuple[Cell, RunFolder]]) -> None:
    if jax.process_index() == 0:
        for _, f in todo:
            shutil.rmtree(f.checkpoint_path, ignore_errors=True)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("fdrl: old checkpoints removed")


@dataclasses.dataclass
class _Session:
    """One group's run under way: the round state, records and checkpoints that its chunks advance."""

    plan: Plan
    compiled: Any
    state: Any
    start: int  # the first round this command runs (after a resume, the checkpoint's)
    records: list[CellRecord]
    checkpoints: list[Checkpoints]  # empty without --checkpoint-every or --resume, until a Ctrl-C
    open_checkpoints: Callable[[], list[Checkpoints]]
    console: Console
    last_saved: int
    steady_s: float = 0.0  # wall time of the chunks after the first (which may include a warm-up)
    steady_rounds: int = 0

    @property
    def config(self) -> Config:
        return self.plan.todo[0][0].config

    @property
    def seeds(self) -> list[int]:
        return [c.config.seeds for c, _ in self.plan.todo]

    @property
    def offsets(self) -> np.ndarray:  # cell j's runs are offsets[j]:offsets[j + 1] of the batched axis
        return np.cumsum([0] + self.seeds)

    @property
    def steps_per_round(self) -> int:
        return local_steps(self.config) * self.config.clients * sum(self.seeds)

    def kept(self, what: str) -> str:  # which checkpoint an error leaves behind
        return f"last {what}: round {self.last_saved}" if self.checkpoints and self.last_saved else "no checkpoint kept"

    def cell_state(self, j: int) -> Any:  # cell j's runs (the whole tree, not a copy of it, for a group of one)
        offsets = self.offsets
        return self.state if len(self.plan.todo) == 1 else \
            jax.tree.map(lambda x: x[offsets[j]:offsets[j + 1]], self.state)


def _start(plan: Plan, compiled: Any, group: list[Cell], opened: contextlib.ExitStack, keep_checkpoints: bool,
           resume: bool, tensorboard: bool, console: Console) -> _Session:
    """Restore or make the round state; process 0 writes each cell's config.json and opens its records."""
    def open_checkpoints():  # entered one by one, so that those made before a failing one are closed too
        return [opened.enter_context(contextlib.closing(Checkpoints(f.checkpoint_path))) for _, f in plan.todo]

    checkpoints = open_checkpoints() if keep_checkpoints else []
    with on_worker_failure(plan.names, "while the round state was made or restored", "no round ran"):
        start, state = initial_state(plan, checkpoints, resume, console)
    # a host task's environments are closed when the run ends, however it ends: a process that runs one
    # cell after another (`fdrl table`, a notebook) would otherwise keep every earlier run's open
    opened.callback(plan.program.env.release, plan.program.env.host_handles(state))
    # run 0, client 0: sparsity and buffer size (gathered to every process when the clients are sharded)
    first = sharding.gather(lambda c: jax.tree.map(lambda x: x[0, 0], c), state.clients, plan.program.shardings)
    primary = jax.process_index() == 0  # multi-host: every process computes, process 0 alone writes files
    records = []
    for c, f in plan.todo:
        if primary:
            f.path.mkdir(parents=True, exist_ok=True)
            f.summary_path.unlink(missing_ok=True)  # a forced or resumed cell is unfinished until its new summary
            f.write_json("config.json", run_meta(c, plan.program.strategy, first.agent, first.buffer, group,
                                                 plan.program.env))
        records.append(opened.enter_context(CellRecord(f, c.config.seeds, start, primary, tensorboard)))
    console = console if primary else Console(quiet=True)
    return _Session(plan, compiled, state, start, records, checkpoints, open_checkpoints, console, start)


def _run_chunks(s: _Session, checkpoint_every: int, progress: bool, on_chunk: Callable[[int], None] | None
                ) -> int | None:
    """Every chunk from the start: run it, record its rounds, save a checkpoint when due; a stop request
    (Ctrl-C, SIGTERM) is honoured after the chunk in flight is recorded and saved. One that came during
    the last chunk is returned (its signal), for the caller to honour once the run is summarised."""
    config = s.config
    chunk_rounds = min(config.chunk_rounds, config.rounds)
    columns = [TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} rounds"),
               TextColumn("{task.fields[speed]}"), TextColumn("return {task.fields[ret]}"),
               TimeElapsedColumn(), TimeRemainingColumn()]
    with stop_requests() as requested, \
            Progress(*columns, console=s.console, disable=not progress, transient=True) as bar:
        task = bar.add_task(config.label, total=config.rounds, completed=s.start, speed="", ret="")
        for chunk_start in range(s.start, config.rounds, chunk_rounds):
            n = min(chunk_rounds, config.rounds - chunk_start)
            interrupted = _one_chunk(s, chunk_start, n, chunk_rounds, on_chunk) or bool(requested)
            done = chunk_start + n
            speed = f"{s.steady_rounds * s.steps_per_round / s.steady_s:,.0f} env steps/s" if s.steady_s > 0 else ""
            ret = np.mean(s.records[0].per_round[-1])
            bar.update(task, completed=done, speed=speed, ret=f"{ret:.1f}")
            if not progress:
                s.console.print(f"round {done:4d}/{config.rounds}  return {ret:9.2f}  {speed}")
            _checkpoint(s, done, interrupted, checkpoint_every)
            if interrupted and done == config.rounds:
                return _signum(requested)
            if interrupted:
                raise Interrupted(f"interrupted after round {done}; checkpoint saved, continue with --resume",
                                  _signum(requested))
    return None


def _signum(requested: list[int]) -> int:
    return signal.SIGTERM if signal.SIGTERM in requested else signal.SIGINT


def _one_chunk(s: _Session, chunk_start: int, n: int, chunk_rounds: int,
               on_chunk: Callable[[int], None] | None) -> bool:
    """Run one chunk (its `n` rounds) and record them; True when a Ctrl-C came while it ran."""
    t0, out, interrupted = time.perf_counter(), None, False
    oom = lambda: RunError(f"{s.plan.names}: the device ran out of memory in round {chunk_start + 1} (another "
                           "process on it, or temporaries XLA did not count); the rounds before it are "
                           f"in metrics.jsonl ({s.kept('checkpoint')}); free the device or run fewer "
                           "seeds or clients at once")
    try:
        with on_out_of_memory(oom), on_worker_failure(s.plan.names, f"in round {chunk_start + 1}", "the rounds before "
                                                      f"it are in metrics.jsonl ({s.kept('checkpoint')})"):
            out = s.compiled(s.state, chunk_start)
            metrics = jax.tree.map(np.asarray, out[1])  # synchronises with the device
        if on_chunk is not None:
            on_chunk(chunk_start + n)
    except KeyboardInterrupt:  # the chunk in flight finishes, then it is written and saved
        if out is None:
            raise
        metrics, interrupted = jax.tree.map(np.asarray, out[1]), True
    s.state = out[0]
    if chunk_start > s.start:
        s.steady_s, s.steady_rounds = s.steady_s + time.perf_counter() - t0, s.steady_rounds + chunk_rounds
    _record(s, metrics, chunk_start, n)
    return interrupted


@contextlib.contextmanager
def on_worker_failure(names: str, where: str, left: str):
    """A RunError naming the host worker that ended or failed in the block (itself, or inside XLA's error
    for a host call), `where` it did and what the run `left`, instead of a traceback."""
    try:
        yield
    except (jax.errors.JaxRuntimeError, WorkerFailure) as err:
        why = worker_failure(err)
        if why is None:
            raise
        raise RunError(f"{names}: {why} {where}; {left}", code=3) from None


def _record(s: _Session, metrics: dict, chunk_start: int, n: int) -> None:
    """Write the chunk's rounds of every cell, up to the first non-finite loss, which stops the group."""
    offsets, seeds = s.offsets, s.seeds
    bad = first_non_finite(jax.tree.map(lambda x: x[:, :n], metrics))
    n_ok = n if bad is None else bad[2]
    for j, record in enumerate(s.records):
        for i in range(n_ok):
            record.add([round_record(metrics, offsets[j] + k, i, k, chunk_start + i) for k in range(seeds[j])])
        record.flush()
    if bad is not None:
        name, run, i, client = bad
        j = int(np.searchsorted(offsets, run, side="right") - 1)
        raise RunError(f"{s.plan.todo[j][0].name} seed {run - offsets[j]}: non-finite {name} at round "
                       f"{chunk_start + i + 1}, client {client}; run group stopped "
                       f"({s.kept('good checkpoint')})", code=3)


def _checkpoint(s: _Session, done: int, interrupted: bool, checkpoint_every: int) -> None:
    """Save every cell's state after round `done` when due: every `checkpoint_every` rounds, at the end,
    and on a stop request (Ctrl-C always saves)."""
    if interrupted and not s.checkpoints:
        s.checkpoints = s.open_checkpoints()
    if s.checkpoints and (interrupted or done - s.last_saved >= checkpoint_every or done == s.config.rounds):
        for j, ck in enumerate(s.checkpoints):
            ck.save(done, s.cell_state(j))
        s.last_saved = done


def _finish(s: _Session, group: list[Cell], out_root: str | Path, wall: float, compile_s: float) -> list[dict]:
    """Each cell's summary.json (written last: it marks the run finished) and its line on the console."""
    run_stats = {
        "wall_seconds": wall,
        "compile_seconds": compile_s,
        "rounds_per_second": s.steady_rounds / s.steady_s if s.steady_s > 0 else None,
        "client_updates_per_second": s.steady_rounds * s.steps_per_round / s.steady_s if s.steady_s > 0 else None,
        "batched_runs": sum(s.seeds),
        "devices": plan_devices(s.plan),  # that the clients were sharded over
        "resumed_at_round": s.start or None,
        "device": str(jax.devices()[0].device_kind),
    }
    fresh = {}
    for (c, f), record in zip(s.plan.todo, s.records):
        summary = fresh[c.name] = record.summary(c.config, run_stats)
        std = f" ± {summary['final_return_std']:.2f}" if c.config.seeds > 1 else ""
        s.console.print(f"[bold]{c.name}[/] final return (mean of the last {summary['final_window']} rounds): "
                        f"{summary['final_return_mean']:.2f}{std}   wall {wall:.1f} s (compile {compile_s:.1f} s) "
                        f"→ {f.path}")
    return group_summaries(group, out_root, fresh)
