"""Runs killed by SIGKILL at any moment: what they leave on disk is continued by `--resume` (or started by a
plain rerun, where nothing was recorded yet) to the metrics of a run never killed, bit for bit.

A run changes the disk only at its writes, renames, mkdirs and removals (tests/kill_at.py lists them);
between two changes the disk holds still, so killing just before change n, for n drawn over all of a
run's changes, reaches the states a kill at any moment leaves: before the first change (set-up and
compile), and amid its config, rows, checkpoints (orbax's temporary folders, their commit, the removal of
the oldest) and summary. The fast tier draws a few n, one from each stretch of the run's life; the slow
tier more, and kills at drawn times too.
"""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.run_folder import RunFolder
from tests.helpers import TINY_ARGV, tiny_grid
from tests.kill_at import DiskChanges

ROOT = Path(__file__).resolve().parent.parent
KILL_AT = Path(__file__).resolve().parent / "kill_at.py"
# what differs between a run and its continuation by design: time, where it resumed, and how many runs the
# continuing command batched (the cells of a group that had finished are not run again)
TIMINGS = {"wall_seconds", "compile_seconds", "rounds_per_second", "client_updates_per_second", "resumed_at_round",
           "run_dir", "batched_runs"}
GRID = tiny_grid("k")


def _run_argv(out: Path) -> list[str]:
    return ["run", "--out", str(out), "--name", "t", "--no-progress", *TINY_ARGV, "--checkpoint-every", "1"]


def _grid_argv(out: Path) -> list[str]:
    grid = out.parent / "k.toml"
    grid.write_text(GRID)
    return ["grid", str(grid), "--out", str(out), "--no-progress", "--checkpoint-every", "2"]


def _outcome(out: Path) -> dict:
    """Every run folder's rows and its summary less its timings."""
    result = {}
    for folder in sorted(p for p in out.iterdir() if p.is_dir()):
        summary = json.loads((folder / "summary.json").read_text())
        result[folder.name] = (RunFolder(folder).rows(), {k: v for k, v in summary.items() if k not in TIMINGS})
    return result


def _reference(out: Path, argv: list[str]) -> tuple[dict, list[str]]:
    out.mkdir()
    with DiskChanges(out) as disk:
        assert main(argv) == 0
    return _outcome(out), disk.changes


@pytest.fixture(scope="module")
def run_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    return _reference(out, _run_argv(out))


@pytest.fixture(scope="module")
def grid_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid") / "out"
    return _reference(out, _grid_argv(out))


def _draws(changes: list[str], n: int, seed: int) -> list[int]:
    """`n` change numbers (1-based), one drawn from each of n equal stretches of the run's changes; 1 (before
    anything is written) is always the first."""
    rng = np.random.default_rng(seed)
    edges = np.linspace(2, len(changes) + 1, n).astype(int)
    return [1] + [int(rng.integers(lo, max(hi, lo + 1))) for lo, hi in zip(edges[:-1], edges[1:])]


def _kill(argv: list[str], out: Path, at: int) -> None:
    out.mkdir(exist_ok=True)
    proc = subprocess.run([sys.executable, str(KILL_AT), str(at), str(out), *argv], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]


def _continue(argv: list[str], out: Path) -> None:
    """A plain rerun where no run has recorded anything, else --resume; then the finished runs' own command
    again, which must skip them."""
    folders = [RunFolder(p) for p in out.iterdir() if p.is_dir()]
    resume = ["--resume"] if any(f.started() for f in folders) else []
    assert main(argv + resume) == 0
    assert main(argv + ["--resume"]) == 0


def _killed_and_continued(argv, out: Path, reference, at: int) -> None:
    outcome, changes = reference
    _kill(argv, out, at)
    _continue(argv, out)
    assert _outcome(out) == outcome, f"killed before change {at} of {len(changes)}: {changes[at - 1]}"


FAST, SLOW = 4, 16


@pytest.mark.parametrize("draw", range(FAST))
def test_a_run_killed_before_any_change_on_disk_continues_to_the_uninterrupted_metrics(run_reference, tmp_path, draw):
    out = tmp_path / "out"
    at = _draws(run_reference[1], FAST, seed=0)[draw]
    _killed_and_continued(_run_argv(out), out, run_reference, at)


@pytest.mark.slow  # a grid's two groups and a killed rerun: the fast tier kills runs (above)
def test_a_grid_killed_in_its_second_group_resumes_that_group_and_skips_the_first(grid_reference, tmp_path):
    out = tmp_path / "out"
    changes = grid_reference[1]
    second = next(i for i, c in enumerate(changes, 1) if "st+qavg" in c)  # the second group's first change
    at = int(np.random.default_rng(1).integers(second + 5, len(changes)))
    _killed_and_continued(_grid_argv(out), out, grid_reference, at)


@pytest.mark.slow
@pytest.mark.parametrize("draw", range(SLOW))
def test_more_kills_before_drawn_changes_on_disk(run_reference, grid_reference, tmp_path, draw):
    out = tmp_path / "out"
    reference, argv = (run_reference, _run_argv(out)) if draw % 2 == 0 else (grid_reference, _grid_argv(out))
    _killed_and_continued(argv, out, reference, _draws(reference[1], SLOW, seed=2)[draw])


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.8, 0.95])
def test_kills_at_drawn_times_of_the_commands_life(run_reference, tmp_path, fraction):
    """SIGKILL from outside at a time: a share of an uninterrupted subprocess run's wall time."""
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "experiments.cli", *_run_argv(out)]
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=ROOT, capture_output=True, check=True, timeout=600)
    whole = time.perf_counter() - t0
    for p in sorted(out.iterdir()):
        subprocess.run(["rm", "-rf", str(p)], check=True)
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(fraction * whole)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    if out.exists():
        _continue(_run_argv(out), out)
    else:
        assert main(_run_argv(out)) == 0
    assert _outcome(out) == run_reference[0]
