"""`fdrl report`'s figures: per table and task, the global model's learning curves and one figure per
round diagnostic (`fdrl_jax.diagnostics`), each with every run of the table overlaid (mean over seeds,
± std band)."""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from fdrl_jax.diagnostics import DIAGNOSTICS, family, is_diagnostic
from experiments.run_folder import safe_name

# a run's rows -> (rounds (n,), values (n, seeds)), NaN where a seed's row lacks the value
Series = Callable[[dict], tuple[np.ndarray, np.ndarray]]


def series_of(name: str) -> Series:
    """The per-round values of metric `name` of a run (a report's run: its rows and seed count)."""
    def series(run: dict) -> tuple[np.ndarray, np.ndarray]:
        rounds = sorted({r["round"] for r in run["rows"]})
        at = {k: i for i, k in enumerate(rounds)}
        values = np.full((len(rounds), run["seeds"]), np.nan)
        for r in run["rows"]:
            if isinstance(r.get(name), (int, float)):
                values[at[r["round"]], r["seed"]] = r[name]
        return np.asarray(rounds) + 1, values

    return series


def diagnostic_names(runs: list[dict]) -> list[str]:
    """The diagnostics that any of `runs` recorded, in `DIAGNOSTICS`' order (networks sorted)."""
    found = {k for r in runs for row in r["rows"] for k in row if is_diagnostic(k)}
    order = list(DIAGNOSTICS)
    return sorted(found, key=lambda n: (order.index(family(n)), n))


def figure_path(out: Path, kind: str, table_key: str, column: str) -> Path:
    """`kind`: "curves", or a diagnostic's name. One path component whatever a task's name holds."""
    prefix = "curves" if kind == "curves" else "diag-" + kind.replace("/", "-")
    return out / safe_name(f"{prefix}-{table_key}-{column}.png")


def _figures(runs: list[dict], table_key: str, out: Path) -> list[tuple[Path, str, list[dict]]]:
    """(path, "curves" or a diagnostic's name, the runs it overlays) of every figure of one table's runs."""
    figures = []
    for column in dict.fromkeys(r["cell"]["column"] for r in runs):
        members = [r for r in runs if r["cell"]["column"] == column]
        figures += [(figure_path(out, kind, table_key, column), kind, members)
                    for kind in ["curves", *diagnostic_names(members)]]
    return figures


def figure_paths(runs: list[dict], table_key: str, out: Path) -> list[Path]:
    """Every figure that `write_figures` writes for these runs of one table."""
    return [path for path, _, _ in _figures(runs, table_key, out)]


def write_figures(runs: list[dict], table_key: str, out: Path) -> list[Path]:
    """The learning curves and the diagnostics' figures of one table's runs, per task."""
    for path, kind, members in _figures(runs, table_key, out):
        column = members[0]["cell"]["column"]
        if kind == "curves":
            _plot(members, series_of("eval_return"), "return of the global model", f"{column} ({table_key})", path)
        else:
            _plot(members, series_of(kind), kind, f"{kind}: {column} ({table_key})", path)
    return figure_paths(runs, table_key, out)


def _plot(runs: list[dict], series: Series, ylabel: str, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for r in runs:
        x, values = series(r)
        seen = ~np.all(np.isnan(values), axis=1)
        if not seen.any():
            continue
        x, values = x[seen], values[seen]
        mean, std = np.nanmean(values, 1), np.nanstd(values, 1)
        ax.plot(x, mean, label=r["cell"]["row"], lw=1.4)
        ax.fill_between(x, mean - std, mean + std, alpha=0.2)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("communication round")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
