"""Finished runs taken from other folders (`--reuse`) for cells of the same configuration.

The paper's tables share cells: Table 3's Ours+X, Table 4's 50% sparsity and Table 5's 5 clients are
Table 2's configurations. A cell whose configuration (seeds included) equals a finished run's under a
`--reuse` folder is given a copy of that run, its config.json and summary.json naming the cell, instead of
being run again. The copy is assembled in a hidden folder beside the cell's and renamed into place, so a
kill leaves either no copy or a whole one; checkpoints are not copied (a finished run is not resumed). A
cell that another process is running is left to it.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from rich.console import Console

from experiments.cells import Cell, RunError
from experiments.folder_lock import locked
from experiments.run_folder import RunFolder, safe_name, same_config, write_json


def finished_runs(sources: list[Path]) -> list[RunFolder]:
    """The finished runs directly under each source folder, in name order."""
    runs = []
    for source in sources:
        if not source.is_dir():
            raise RunError(f"reuse: {source} is not a folder; name folders that hold finished runs")
        runs += [f for f in map(RunFolder, sorted(source.iterdir())) if f.summary_path.is_file()
                 and f.recorded_config() is not None and not f.path.name.startswith(".")]
    return runs


def reuse_finished(cells: list[Cell], out_root: str | Path, sources: list[Path],
                   console: Console | None = None) -> list[str]:
    """Copy into `out_root` a finished run of each cell's configuration found under `sources`, where the
    cell's own folder is `_replaceable`. Returns the names of the cells given a copy."""
    console = console or Console()
    runs = finished_runs(sources)
    reused = []
    for cell in cells:
        target, config = RunFolder(Path(out_root) / safe_name(cell.name)), cell.config.to_dict()
        source = next((f for f in runs if f.path.resolve() != target.path.resolve()
                       and same_config(f.recorded_config(), config)), None)
        if source is None or not _replaceable(target, config):
            continue
        try:
            with locked(target.path):  # not while another process runs the cell
                if not _replaceable(target, config):  # it started meanwhile
                    continue
                _copy_run(source, target, cell)
        except RunError as err:
            console.print(f"[yellow]reuse {cell.name}: not copied: {err}[/]", soft_wrap=True)
            continue
        console.print(f"[dim]reuse {cell.name}: the finished run {source.path} (same configuration)[/]",
                      soft_wrap=True)
        reused.append(cell.name)
    return reused


def _replaceable(target: RunFolder, config: dict) -> bool:
    """The folder holds nothing a rerun would lose: no summary, rounds, checkpoint or foreign file, and no
    record of another configuration (those are the planner's to refuse or continue)."""
    recorded = target.recorded_config()
    return not (target.summary_path.exists() or target.started() or target.foreign_files()
                or (recorded is not None and not same_config(recorded, config)))


def _copy_run(source: RunFolder, target: RunFolder, cell: Cell) -> None:
    """`source`'s record as `cell`'s run: metrics.jsonl as it is, config.json and summary.json naming the
    cell and the run that made the record."""
    staging = target.path.with_name(f".{target.path.name}.reuse.tmp")
    shutil.rmtree(staging, ignore_errors=True)  # what a killed copy left
    staging.mkdir(parents=True)
    shutil.copyfile(source.metrics_path, staging / "metrics.jsonl")
    summary = source.summary()
    origin = summary.get("reused_from") or str(source.path)  # a copy's copy names the run that ran
    meta = json.loads((source.path / "config.json").read_text())
    meta.update(name=cell.name, reused_from=origin)
    if cell.spec is not None:
        meta["cell"] = cell.spec._asdict()
    write_json(staging / "config.json", meta)
    summary = {**summary, "run_dir": str(target.path), "reused_from": origin}
    write_json(staging / "summary.json", summary)
    # nothing in it that a rerun would lose (a config.json, an empty checkpoint folder, the lock file held)
    shutil.rmtree(target.path)
    staging.rename(target.path)
