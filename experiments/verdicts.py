"""The paper's claims, table by table, held against a report's runs.

Each claim is a pair of the paper's cells and the direction of the paper's own numbers between them:
- Tables 1, 2 and 5: Ours+X against X, per task and setting (ψ, or the number of clients);
- Table 3: ST+X and AM+X against X, and Ours+X against each of X, ST+X and AM+X ("both configurations
  are outperformed by the full version"); X is Table 3's own run where there is one, else Table 2's of the
  same schedule (the paper gives X's figure in Table 2);
- Table 4: Ours+X at 70% and 90% sparsity against 50% ("increasing sparsity ... leads to a decline").

The runs of a pair are compared as `experiments/compare.py` compares them (bootstrap difference over
seeds, probability of improvement, verdict); RULE says how a claim and a table are read.
"""
from __future__ import annotations

from typing import NamedTuple

from experiments.compare import base_label, compare, partner, verdict

READINGS = ("reproduced", "contradicted", "inconclusive")
RULE = ("A claim is reproduced where the paired verdict goes the paper's way at 95%, contradicted where it goes "
        "the other way, inconclusive where the difference's interval holds 0. A table is reproduced where at "
        "least half of its claims are reproduced and none is contradicted, not reproduced where some are "
        "contradicted and no more are reproduced, and inconclusive otherwise.")


class Claim(NamedTuple):
    table: int
    task: str
    baseline: str  # the report row of the run compared against
    variant: str
    paper_baseline: float
    paper_variant: float
    baseline_mean: float
    baseline_std: float
    variant_mean: float
    variant_std: float
    difference: float
    low: float
    high: float
    improvement: float
    verdict: str
    reading: str
    seeds: tuple[int, int]
    variant_iqm: float | None  # with the report's --iqm: the variant's IQM over seeds and its 95% interval
    variant_iqm_low: float | None
    variant_iqm_high: float | None


def _against(table: int, label: str, setting: str) -> list[tuple[tuple[int, ...], str, str]]:
    """What the paper holds a run of (table, label, setting) against: (tables to look in, label, setting)."""
    x = base_label(label)
    if x is None:
        return []
    if table in (1, 2, 5):
        return [((table,), x, setting)] if label.startswith("Ours+") else []
    if table == 3:
        more = [((3,), p + x, "") for p in ("ST+", "AM+")] if label.startswith("Ours+") else []
        return [((3, 2), x, "")] + more
    if table == 4 and setting != "sparsity=0.5":
        return [((4,), label, "sparsity=0.5")]
    return []


def _index(runs: list[dict]) -> dict[tuple, list[dict]]:
    """Runs by (table, task, label, setting): several where a flag was swept."""
    out: dict[tuple, list[dict]] = {}
    for r in runs:
        out.setdefault((r["cell"]["table"], r["cell"]["column"], r["label"], r["cell"]["setting"]), []).append(r)
    return out


def _reading(paper_x: float, paper_y: float, said: str) -> str:
    if said == "no difference at 95%" or paper_x == paper_y:
        return "inconclusive"
    return "reproduced" if (said == "better") == (paper_y > paper_x) else "contradicted"


def claims(runs: list[dict]) -> tuple[list[Claim], list[str]]:
    """The paper's claims that the runs can answer, and a note per claim they cannot."""
    index, out, notes = _index(runs), [], []
    for y in runs:
        table, task = y["cell"]["table"], y["cell"]["column"]
        for tables, label, setting in _against(table or 0, y["label"], y["cell"]["setting"]):
            found = next((index[k] for t in tables if (k := (t, task, label, setting)) in index), None)
            where = f"Table {table}, {y['cell']['row']} on {task}"
            if found is None:
                notes.append(f"{where}: no run of {label}{f' ({setting})' if setting else ''} to hold it against")
                continue
            x, differ = partner(y, found)
            if differ:
                notes.append(f"{where}: not held against {x['cell']['row']}, their settings differ in "
                             f"{', '.join(differ)}")
            elif not (x["cell"]["paper"] and y["cell"]["paper"]):
                notes.append(f"{where}: the paper gives no figure for it or for {x['cell']['row']}")
            elif min(x["seeds"], y["seeds"]) < 2:
                notes.append(f"{where}: one seed, no interval")
            else:
                out.append(_claim(x, y))
    return out, notes


def _claim(x: dict, y: dict) -> Claim:
    xs, ys = x["summary"]["final_return_seeds"], y["summary"]["final_return_seeds"]
    d, lo, hi, p, _, _ = compare(xs, ys)
    said = verdict(lo, hi)
    px, py = x["cell"]["paper"][0], y["cell"]["paper"][0]
    sx, sy = x["summary"], y["summary"]
    return Claim(y["cell"]["table"], y["cell"]["column"], x["cell"]["row"], y["cell"]["row"], px, py,
                 sx["final_return_mean"], sx["final_return_std"], sy["final_return_mean"], sy["final_return_std"],
                 d, lo, hi, p, said, _reading(px, py, said), (len(xs), len(ys)), *y.get("iqm", (None,) * 3))


def table_reading(rows: list[Claim]) -> str:
    counts = {r: sum(c.reading == r for c in rows) for r in READINGS}
    if counts["contradicted"] == 0 and counts["reproduced"] > 0 and 2 * counts["reproduced"] >= len(rows):
        return "reproduced"
    if counts["contradicted"] > 0 and counts["contradicted"] >= counts["reproduced"]:
        return "not reproduced"
    return "inconclusive"


def _budget(runs: list[dict]) -> str:
    """Seeds, clients and per-client schedule of a table's runs, per task."""
    by_task: dict[str, set] = {}
    for r in runs:
        c = r["config"]
        by_task.setdefault(r["cell"]["column"], set()).add(
            (c.get("seeds"), c.get("clients"), c.get("rounds"), r["local_steps"]))
    parts = []
    for task, budgets in by_task.items():
        text = " / ".join(f"{s} seeds, {k} clients, {n} rounds × {m} steps" for s, k, n, m in sorted(budgets, key=str))
        parts.append(f"{task}: {text}")
    return "; ".join(parts)


def markdown(rows: list[Claim], notes: list[str], runs: list[dict], titles: dict[int, str]) -> list[str]:
    if not rows and not notes:
        return []
    lines = ["## Against the paper", "", RULE, ""]
    iqm = all(c.variant_iqm is not None for c in rows)
    for table in sorted({c.table for c in rows}):
        mine = [c for c in rows if c.table == table]
        counts = ", ".join(f"{sum(c.reading == r for c in mine)} {r}" for r in READINGS)
        budget = _budget([r for r in runs if r["cell"]["table"] == table])
        lines += [f"### {titles.get(table, f'Table {table}')}: {table_reading(mine)}", "",
                  f"{len(mine)} claim{'s' * (len(mine) != 1)}: {counts}. Budget: {budget}.",
                  "", *_claim_table(mine, iqm), ""]
    return lines + [f"- {n}" for n in notes] + ([""] if notes else [])


def _claim_table(rows: list[Claim], iqm: bool) -> list[str]:
    header = ["Task", "Method", "against", "paper", "ours"] + (["IQM [95% CI]"] if iqm else []) + [
        "difference [95% CI]", "P(improvement)", "verdict", "reading"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for c in rows:
        cells = [c.task, c.variant, c.baseline, f"{c.paper_baseline:.2f} → {c.paper_variant:.2f}",
                 f"{c.baseline_mean:.2f} ± {c.baseline_std:.2f} → {c.variant_mean:.2f} ± {c.variant_std:.2f}"]
        if iqm:
            cells.append(f"{c.variant_iqm:.2f} [{c.variant_iqm_low:.2f}, {c.variant_iqm_high:.2f}]")
        cells += [f"{c.difference:+.2f} [{c.low:+.2f}, {c.high:+.2f}]", f"{c.improvement:.2f}", c.verdict, c.reading]
        lines.append("| " + " | ".join(cells) + " |")
    return lines
