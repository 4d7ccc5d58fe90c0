"""Paired comparisons of a report: each ST+X, AM+X and Ours+X run against its baseline X, and each run of a
sweep against the sweep's first.

For a pair (X's final returns x over seeds, the variant's y) the report gives:
- the difference of means, mean(y) - mean(x), with a 95% percentile bootstrap interval (the seeds of each
  run resampled with replacement, independently: the runs' seeds are not paired draws);
- the probability of improvement P(Y > X) as rliable defines it: the fraction of (x_i, y_j) pairs with
  y_j > x_i, ties counted half (the Mann-Whitney U statistic over m n), with its bootstrap interval;
- a verdict: "better" where the difference's interval lies above 0, "worse" where it lies below, else
  "no difference at 95%".

A pair is formed only where the two runs share their task, table, setting and schedule (clients, rounds,
local steps, TD3 and environment settings); where they do not, the report says which fields differ.

A sweep (runs of one method and task whose configs differ, e.g. in `--td3.hidden`, or a grid's cells of
one method) also compares each of its runs with its first in the report's order: the verdict on the flag
swept. Within a paper's table only runs of one setting form a sweep.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

VARIANTS = ("ST+", "AM+", "Ours+")
# what may differ between X and its variant: the method, the two modules and their settings, the seeds
METHOD_FIELDS = {"method", "st", "am", "sparse", "aux", "seeds", "seed", "chunk_rounds", "diagnose_returns", "qavg",
                 "fedkl", "frd", "afedpg", "sccd"}
# what two runs of a sweep may differ in without being told apart by it
NOT_SWEPT = {"seeds", "seed", "chunk_rounds", "diagnose_returns"}
RESAMPLES = 5000


class Comparison(NamedTuple):
    baseline: str  # the row of X (of a sweep: its first run)
    variant: str  # the row of ST+X, AM+X or Ours+X (of a sweep: another of its runs)
    column: str  # the task
    table: int | None
    difference: float  # mean(variant) - mean(baseline)
    low: float
    high: float
    improvement: float  # P(variant > baseline)
    improvement_low: float
    improvement_high: float
    verdict: str
    seeds: tuple[int, int]  # (baseline's, variant's)


def probability_of_improvement(x, y) -> float:
    """P(Y > X): the fraction of pairs (x_i, y_j) with y_j > x_i, ties counted half."""
    x, y = np.asarray(x, np.float64)[:, None], np.asarray(y, np.float64)[None, :]
    return float(((y > x) + 0.5 * (y == x)).mean())


def _resample(values: np.ndarray, rng, n: int) -> np.ndarray:
    return values[rng.integers(0, len(values), size=(n, len(values)))]


def compare(x, y, resamples: int = RESAMPLES, seed: int = 0) -> tuple[float, float, float, float, float, float]:
    """(difference, low, high, P(Y > X), low, high) of the variant's seeds y against the baseline's x."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 2 or len(y) < 2:
        raise ValueError("a bootstrap interval needs at least 2 seeds per run")
    rng = np.random.default_rng(seed)
    bx, by = _resample(x, rng, resamples), _resample(y, rng, resamples)
    diffs = by.mean(1) - bx.mean(1)
    pois = ((by[:, None, :] > bx[:, :, None]) + 0.5 * (by[:, None, :] == bx[:, :, None])).mean((1, 2))
    low, high = np.percentile(diffs, [2.5, 97.5])
    p_low, p_high = np.percentile(pois, [2.5, 97.5])
    return (float(y.mean() - x.mean()), float(low), float(high), probability_of_improvement(x, y),
            float(p_low), float(p_high))


def verdict(low: float, high: float) -> str:
    return "better" if low > 0 else "worse" if high < 0 else "no difference at 95%"


def base_label(label: str) -> str | None:
    """'Ours+QAvg' -> 'QAvg'; None for a plain baseline."""
    for prefix in VARIANTS:
        if label.startswith(prefix):
            return label[len(prefix):]
    return None


def schedule_difference(a: dict, b: dict, prefix: str = "", ignore: set[str] = METHOD_FIELDS) -> list[str]:
    """The config fields outside `ignore` (top-level names) on which two recorded configs differ, dotted."""
    out = []
    for key in sorted(set(a) | set(b)):
        if not prefix and key in ignore:
            continue
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += schedule_difference(va, vb, f"{prefix}{key}.", ignore)
        elif va != vb:
            out.append(prefix + key)
    return out


def _cell_key(run: dict, label: str) -> tuple:
    return run["cell"]["table"], run["cell"]["column"], run["cell"]["setting"], label


def pair_runs(runs: list[dict]) -> tuple[list[tuple[dict, dict]], list[str]]:
    """(baseline, variant) pairs among report runs, and one note per variant that found no comparable X.

    A run is matched on its table, task and setting; its baseline is a run of the bare label with the
    same settings (in a sweep, the one of its own values)."""
    baselines: dict[tuple, list[dict]] = {}
    for r in runs:
        if base_label(r["label"]) is None:
            baselines.setdefault(_cell_key(r, r["label"]), []).append(r)
    pairs, notes = [], []
    for r in runs:
        base = base_label(r["label"])
        if base is None:
            continue
        candidates = baselines.get(_cell_key(r, base), [])
        if not candidates:
            notes.append(f"{r['cell']['row']} on {r['cell']['column']}: no {base} run to compare with")
            continue
        x, differ = partner(r, candidates)
        if differ:
            notes.append(f"{r['cell']['row']} on {r['cell']['column']}: not compared with {x['cell']['row']}, "
                         f"their settings differ in {', '.join(differ)}")
            continue
        pairs.append((x, r))
    return pairs, notes


def partner(run: dict, candidates: list[dict]) -> tuple[dict, list[str]]:
    """Of the runs `run` may be compared with (a sweep's, say), the one of its own settings and no
    difference; else the first and the fields on which it differs."""
    for x in candidates:
        if not schedule_difference(x["config"], run["config"]):
            return x, []
    return candidates[0], schedule_difference(candidates[0]["config"], run["config"])


def sweep_pairs(runs: list[dict]) -> list[tuple[dict, dict]]:
    """(first, other) for each run of a sweep but its first, in the report's order: runs of one label and
    task whose configs differ, outside the paper's tables (where a grid records its swept values as the
    setting) or within one setting of a table (whose settings are the paper's conditions, not treatments)."""
    sweeps: dict[tuple, list[dict]] = {}
    for r in runs:
        key = _cell_key(r, r["label"])
        sweeps.setdefault(key if r["cell"]["table"] is not None else (None, key[1], key[3]), []).append(r)
    return [(group[0], r) for group in sweeps.values() for r in group[1:]
            if schedule_difference(group[0]["config"], r["config"], ignore=NOT_SWEPT)]


def comparisons(runs: list[dict]) -> tuple[list[Comparison], list[str]]:
    pairs, notes = pair_runs(runs)
    pairs += sweep_pairs(runs)
    out = []
    for x, y in pairs:
        xs, ys = x["summary"]["final_return_seeds"], y["summary"]["final_return_seeds"]
        if min(len(xs), len(ys)) < 2:
            notes.append(f"{y['cell']['row']} on {y['cell']['column']}: one seed, no interval")
            continue
        d, lo, hi, p, p_lo, p_hi = compare(xs, ys)
        out.append(Comparison(x["cell"]["row"], y["cell"]["row"], y["cell"]["column"], y["cell"]["table"], d, lo,
                              hi, p, p_lo, p_hi, verdict(lo, hi), (len(xs), len(ys))))
    return out, notes


def markdown(rows: list[Comparison], notes: list[str]) -> list[str]:
    if not rows and not notes:
        return []
    lines = ["## Paired comparisons", "",
             "| Task | Method | against | difference [95% CI] | P(improvement) [95% CI] | seeds | verdict |",
             "|---|---|---|---|---|---|---|"]
    for c in rows:
        lines.append(f"| {c.column} | {c.variant} | {c.baseline} | {c.difference:+.2f} [{c.low:+.2f}, {c.high:+.2f}] "
                     f"| {c.improvement:.2f} [{c.improvement_low:.2f}, {c.improvement_high:.2f}] "
                     f"| {c.seeds[0]} / {c.seeds[1]} | {c.verdict} |")
    lines += ["", "Difference: the variant's mean final return minus the baseline's; intervals are percentile "
              f"bootstraps over seeds ({RESAMPLES} resamples); P(improvement) as rliable defines it. "
              "Verdict from the difference's interval.", ""]
    return lines + [f"- {n}" for n in notes] + ([""] if notes else [])
