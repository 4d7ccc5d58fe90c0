"""Cells and groups, and how a run group stops: what the runner's modules share.

A *cell* is one configuration with all its seeds, written to one run folder (experiments.run_folder). Cells
whose configs differ only in seed, number of seeds or observation-noise level share one compiled program:
`group_cells` puts them in one *group*, whose runs (every seed of every cell) are the outer vmapped
`runs` axis; psi becomes a per-run leaf of the clients' centres.
"""
from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
from typing import NamedTuple

from fdrl_jax.config import Config
from experiments.run_folder import tensorboard_missing


class CellSpec(NamedTuple):
    """Where a cell sits in a report: `row` (label and setting), `column` (task), the paper's value."""

    table: int | None
    row: str
    column: str
    setting: str  # "obs_noise=1", "sparsity=0.7", "clients=10", a grid's axes, or ""
    paper: tuple[float, float] | None = None
    index: int = 0  # position in its table or grid (report order)


class Cell(NamedTuple):
    name: str  # run folder name under the output root
    config: Config  # validated
    spec: CellSpec | None = None


class RunError(Exception):
    """A run group could not go on. `code`: the exit status, 2 for what the user must change (an
    unfinished folder without --resume, ...), 3 for a failed run (a non-finite loss)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class Interrupted(Exception):
    """Ctrl-C or SIGTERM: the rounds so far are written and checkpointed. `signum`: which of the two."""

    def __init__(self, message: str, signum: int = signal.SIGINT):
        super().__init__(message)
        self.signum = signum


@contextlib.contextmanager
def stop_requests():
    """While the rounds run, Ctrl-C and SIGTERM (a cluster's scheduler preempting the job, `kill`) are
    requests, collected in the yielded list: the chunk in flight finishes and is written and saved before
    the run stops, wherever the signal lands (raising at once, as Python does, could land between writing
    a chunk and saving it). A second Ctrl-C stops at once. Signals are the main thread's alone; elsewhere
    nothing changes."""
    requested: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield requested
        return

    def handler(signum, frame):
        if signum == signal.SIGINT and signal.SIGINT in requested:
            raise KeyboardInterrupt
        requested.append(signum)

    old = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield requested
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def group_key(config: Config) -> Config:
    return config.replace(seed=0, seeds=1, env=dataclasses.replace(config.env, obs_noise=0.0))


def group_cells(cells: list[Cell]) -> list[list[Cell]]:
    """Cells sharing one compiled program, in first-appearance order."""
    groups: dict[Config, list[Cell]] = {}
    for cell in cells:
        groups.setdefault(group_key(cell.config), []).append(cell)
    return list(groups.values())


def check_controls(force: bool, resume: bool, tensorboard: bool, reuse: list | None = None) -> None:
    """Conflicting or unavailable run controls, refused before anything is compiled or written."""
    if force and resume:
        raise RunError("force and resume: choose one (force starts the cells over, resume continues them)")
    if force and reuse:
        raise RunError("force and reuse: choose one (force reruns the cells, reuse copies finished runs of them)")
    if tensorboard and (why := tensorboard_missing()):
        raise RunError(f"tensorboard: {why}")
