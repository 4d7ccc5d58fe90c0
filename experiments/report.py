"""`fdrl report FOLDER...`: the paper-format tables of one or more folders of finished runs, merged, with
paired comparisons, curves and (optionally) IQMs.

Writes `report.md` (one table per paper table, or one for runs outside the presets: mean ± std over seeds
of the final return, the paper's value beside it; then each ST+X, AM+X and Ours+X against X, as
`experiments/compare.py` computes it; then the paper's claims table by table, `experiments/verdicts.py`),
`report.csv` (one line per run), `comparisons.csv` (one line per pair), `verdicts.csv` (one per claim),
one learning-curve plot per table and task (`curves-<table>-<task>.png`: mean over seeds with a ± std
band) and one plot per round diagnostic that the runs recorded (`diag-<name>-<table>-<task>.png`,
`experiments/report_figures.py`). With `iqm`, the interquartile mean over seeds and its 95% bootstrap
interval (rliable's point estimate; seeds resampled with replacement) are added to both files.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from experiments.compare import Comparison, comparisons, markdown
from experiments.presets import TITLES
from experiments.report_figures import figure_paths, write_figures
from experiments.run_folder import RunFolder, write_text
from experiments.verdicts import Claim, claims
from experiments.verdicts import markdown as claims_markdown


class ReportError(ValueError):
    pass


def load_runs(folder: Path) -> tuple[list[dict], list[str]]:
    """(finished runs, names of unfinished ones) under `folder`, or `folder` itself where it is one run's;
    a run folder that fdrl did not write as it reads (a damaged or hand-edited file) is refused by name,
    before anything is written."""
    try:
        is_dir = folder.is_dir()
    except OSError as err:  # a name too long to look up
        raise ReportError(f"folder: {str(folder)[:80]!r}: {err.strerror}") from None
    if not is_dir:
        raise ReportError(f"folder: {folder} is not a directory")
    one = (folder / "config.json").exists()  # one run's own folder
    runs, unfinished = [], []
    # hidden folders are never runs (safe_name): a copy that `--reuse` was assembling when it was killed
    for path in [folder] if one else sorted(p for p in folder.iterdir()
                                            if not p.name.startswith(".") and (p / "config.json").exists()):
        f = RunFolder(path)
        try:
            meta = _read_json(path / "config.json")
            if not f.summary_path.exists():
                unfinished.append(path.name)
                continue
            runs.append(_checked_run(f, meta, _read_json(f.summary_path)))
        except _Damaged as err:
            raise ReportError(f"folder: {path} is not a run folder written by fdrl ({err}); move it out of "
                              f"{folder} or delete it") from None
    return runs, unfinished


class _Damaged(Exception):
    pass


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:  # ValueError: bad JSON or bytes that are not UTF-8
        raise _Damaged(f"{path.name}: {type(err).__name__}: {err}") from None


def _need(ok: bool, where: str, what: str) -> None:
    if not ok:
        raise _Damaged(f"{where}: expected {what}")


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _checked_run(f: RunFolder, meta: Any, summary: Any) -> dict:
    """The report's view of one finished run, each field it reads checked for its type."""
    _need(isinstance(meta, dict) and isinstance(meta.get("config"), dict), "config.json", "an object with a config")
    config, label = meta["config"], meta.get("label")
    seeds, task = config.get("seeds"), config.get("task")
    _need(isinstance(label, str), "config.json label", "a string")
    _need(isinstance(task, str) and isinstance(seeds, int) and seeds >= 1, "config.json config",
          "a task (string) and seeds (integer >= 1)")
    cell = meta.get("cell") or {"table": None, "row": label, "column": task, "setting": "", "paper": None}
    _need(isinstance(cell, dict) and all(isinstance(cell.get(k), str) for k in ("row", "column", "setting"))
          and (cell.get("table") is None or isinstance(cell["table"], int))
          and (cell.get("paper") is None or isinstance(cell["paper"], list) and all(map(_number, cell["paper"]))),
          "config.json cell", "table (integer or null), row, column, setting (strings), paper (numbers or null)")
    _need(isinstance(summary, dict) and all(_number(summary.get(k)) for k in
                                            ("final_return_mean", "final_return_std", "rounds", "wall_seconds")),
          "summary.json", "numbers final_return_mean, final_return_std, rounds and wall_seconds")
    finals = summary.get("final_return_seeds")
    _need(isinstance(finals, list) and len(finals) == seeds and all(map(_number, finals)),
          "summary.json final_return_seeds", f"a list of {seeds} numbers (one per seed)")
    steps = meta.get("local_steps")  # the resolved period, where the config leaves it to the task (None)
    return {"name": f.path.name, "cell": cell, "summary": summary, "folder": f, "seeds": seeds, "label": label,
            "config": config, "local_steps": steps if isinstance(steps, int) else config.get("local_steps"),
            "rows": _checked_rows(f, seeds)}


def _checked_rows(f: RunFolder, seeds: int) -> list[dict]:
    try:
        lines = f.metrics_path.read_text().splitlines() if f.metrics_path.exists() else []
    except (OSError, ValueError) as err:
        raise _Damaged(f"metrics.jsonl: {type(err).__name__}: {err}") from None
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            row = None
        _need(isinstance(row, dict) and isinstance(row.get("round"), int) and row["round"] >= 0
              and isinstance(row.get("seed"), int) and 0 <= row["seed"] < seeds and _number(row.get("eval_return")),
              f"metrics.jsonl line {i}", f"an object with round (integer >= 0), seed (in 0..{seeds - 1}) and "
              "eval_return (a number)")
        rows.append(row)
    _need(bool(rows), "metrics.jsonl", "one row per round and seed (a finished run has them)")
    return rows


def iqm(values) -> float:
    """Interquartile mean: the mean after cutting 25% of the values at each end (scipy's trim_mean, as rliable)."""
    from scipy.stats import trim_mean

    return float(trim_mean(np.asarray(values, np.float64), 0.25))


def iqm_interval(values, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    x = np.asarray(values, np.float64)
    stats = [iqm(rng.choice(x, size=len(x), replace=True)) for _ in range(resamples)]
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def _fmt(mean, std) -> str:
    return f"{mean:.2f} ± {std:.2f}"


def _table_key(table: int | None) -> str:
    return f"t{table}" if table else "runs"


MANIFEST = ".fdrl-report"  # the names of the files that reports wrote in a folder: the only ones a report replaces


def _claim(out: Path, paths: list[Path]) -> None:
    """Refuse to replace a file that no report wrote; then record `paths` as the report's own."""
    manifest = out / MANIFEST
    try:
        own = set(manifest.read_text().splitlines())
    except (OSError, ValueError):
        own = set()
    if other := next((p for p in paths if p.exists() and p.name not in own), None):
        raise ReportError(f"out: {other} exists and no fdrl report wrote it; name another --out, or move it")
    write_text(manifest, "".join(f"{n}\n" for n in sorted(own | {p.name for p in paths})))


def merge_runs(folders: list[Path]) -> tuple[list[dict], list[str]]:
    """The finished runs of several folders as one report; runs of one cell each get a row of their own."""
    runs, unfinished = [], []
    for folder in folders:
        found, late = load_runs(folder)
        unfinished += [str(folder / name) for name in late] if len(folders) > 1 else late
        runs += found
    _name_sweeps(runs)
    runs.sort(key=lambda r: (r["cell"]["table"] or 0, r["cell"].get("index", 0), r["name"]))
    return runs, unfinished


def _flat(config: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in config.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {prefix + key: value})
    return out


def _name_sweeps(runs: list[dict]) -> None:
    """Runs of one cell (a flag swept, or one configuration run twice) are each named in their row by their
    run name (with its parent folder where two share one) and the config fields on which they differ."""
    cells: dict[tuple, list[dict]] = {}
    for r in runs:
        cells.setdefault((r["cell"]["table"], r["cell"]["row"], r["cell"]["column"], r["cell"]["setting"]), []).append(r)
    for group in (g for g in cells.values() if len(g) > 1):
        flat = [_flat(r["config"]) for r in group]
        fields = sorted(k for k in set().union(*flat) if len({repr(f.get(k)) for f in flat}) > 1)
        names = [r["name"] for r in group]
        for r, config in zip(group, flat):
            name = r["name"] if names.count(r["name"]) == 1 else f"{r['folder'].path.parent.name}/{r['name']}"
            what = ", ".join(f"{k}={config.get(k)}" for k in fields)
            r["cell"] = {**r["cell"], "row": f"{r['cell']['row']} ({name}{': ' + what if what else ''})"}


def _table_lines(table, members: list[dict], with_iqm: bool) -> list[str]:
    lines = [f"## {TITLES.get(table, 'Runs')}", ""]
    columns = list(dict.fromkeys(r["cell"]["column"] for r in members))
    rows = list(dict.fromkeys(r["cell"]["row"] for r in members))
    has_paper = any(r["cell"]["paper"] for r in members)
    header = ["Method"] + [c + part for c in columns for part in ((" (ours)", " (paper)") if has_paper else ("",))]
    if with_iqm:
        header += [f"{c} IQM [95% CI]" for c in columns]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = {r["cell"]["column"]: r for r in members if r["cell"]["row"] == row}
        text = [row]
        for c in columns:
            r = cells.get(c)
            text.append(_fmt(r["summary"]["final_return_mean"], r["summary"]["final_return_std"]) if r else "")
            if has_paper:
                text.append(_fmt(*r["cell"]["paper"]) if r and r["cell"]["paper"] else "")
        if with_iqm:
            text += [f"{cells[c]['iqm'][0]:.2f} [{cells[c]['iqm'][1]:.2f}, {cells[c]['iqm'][2]:.2f}]"
                     if c in cells else "" for c in columns]
        lines.append("| " + " | ".join(text) + " |")
    seeds = sorted({r["seeds"] for r in members})
    windows = {r["cell"]["column"]: r["summary"].get("final_window", 10) for r in members}
    window = (str(next(iter(windows.values()))) if len(set(windows.values())) == 1
              else " / ".join(f"{w} ({c})" for c, w in windows.items()))
    copied = [f"{r['cell']['row']} on {r['cell']['column']} ({r['summary']['reused_from']})" for r in members
              if isinstance(r["summary"].get("reused_from"), str)]
    lines += ["", f"Final return: mean of the global model's return over the last {window} rounds; "
              f"mean ± std over {'/'.join(map(str, seeds))} seeds.", ""]
    if copied:  # the same numbers as the run they came from, by construction
        lines += [f"Runs of the same configuration, copied (`--reuse`): {'; '.join(copied)}.", ""]
    return lines


def _write_csv(path: Path, runs: list[dict], with_iqm: bool) -> None:
    fields = ["table", "row", "column", "setting", "mean", "std", "seeds", "paper_mean", "paper_std", "rounds",
              "wall_seconds", "run", "folder"] + (["iqm", "iqm_low", "iqm_high"] if with_iqm else [])
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for r in runs:
            c, s = r["cell"], r["summary"]
            paper = c["paper"] or (None, None)
            w.writerow([c["table"], c["row"], c["column"], c["setting"], s["final_return_mean"], s["final_return_std"],
                        r["seeds"], paper[0], paper[1], s["rounds"], s["wall_seconds"], r["name"],
                        str(r["folder"].path.parent)]
                       + (list(r["iqm"]) if with_iqm else []))


def _write_rows(path: Path, rows: list[Comparison] | list[Claim], fields: tuple[str, ...]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        w.writerows(rows)


def write_report(folders, out: str | Path | None = None, with_iqm: bool = False,
                 plots: bool = True) -> list[Path]:
    """Report of one folder of runs, or of several merged into one (then `out` is required)."""
    folders = [Path(f) for f in ([folders] if isinstance(folders, (str, Path)) else folders)]
    if len(folders) > 1 and out is None:
        raise ReportError("out: several folders are merged into one report; name where to write it with --out")
    runs, unfinished = merge_runs(folders)
    if not runs:
        raise ReportError(f"folder: no finished run under {', '.join(map(str, folders))} "
                          "(a run is finished once its summary.json exists)")
    out = Path(out) if out else folders[0]
    md, path_csv, path_cmp, path_claims = (out / n for n in ("report.md", "report.csv", "comparisons.csv",
                                                             "verdicts.csv"))
    tables = list(dict.fromkeys(r["cell"]["table"] for r in runs))
    members_of = {t: [r for r in runs if r["cell"]["table"] == t] for t in tables}
    figures = [p for t in tables for p in figure_paths(members_of[t], _table_key(t), out)] if plots else []
    out.mkdir(parents=True, exist_ok=True)
    _claim(out, [md, path_csv, path_cmp, path_claims, *figures])
    if with_iqm:
        for r in runs:
            seeds = r["summary"]["final_return_seeds"]
            r["iqm"] = (iqm(seeds), *iqm_interval(seeds))
    lines, written = [], []
    for table in tables:
        lines += _table_lines(table, members_of[table], with_iqm)
        if plots:
            written += write_figures(members_of[table], _table_key(table), out)
    rows, notes = comparisons(runs)
    lines += markdown(rows, notes)
    held, held_notes = claims(runs)
    lines += claims_markdown(held, held_notes, runs, TITLES)
    if unfinished:
        lines += [f"Unfinished (no summary yet): {', '.join(unfinished)}", ""]
    md.write_text("\n".join(lines))
    _write_csv(path_csv, runs, with_iqm)
    _write_rows(path_cmp, rows, Comparison._fields)
    _write_rows(path_claims, held, Claim._fields)
    return [md, path_csv, path_cmp, path_claims, *written]
