"""One cell's record while its group runs: the metrics log and TensorBoard writer it appends to, the
returns of the rounds so far (those kept from a resumed run included), and the summary written last.
The folder's layout is experiments.run_folder's; the loop that feeds the record is experiments.group_run's."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from fdrl_jax.config import Config
from experiments.run_folder import FINAL_WINDOW, RunFolder, final_return, per_round_returns


def _tensorboard(folder: Path):
    from tensorboardX import SummaryWriter  # present: run_group checked before writing anything

    return SummaryWriter(str(folder / "tensorboard"))


class CellRecord:
    """Opened at the round a run starts (or resumes) from: the folder's rows from later rounds are dropped.
    Only the primary process writes files (multi-host); the others keep the returns and write to devnull.
    A context manager: leaving it closes the log and the writer."""

    def __init__(self, folder: RunFolder, seeds: int, start: int, primary: bool = True, tensorboard: bool = False):
        rows = folder.truncate_rows(start) if primary else folder.rows(start)
        self.folder, self.seeds, self.primary = folder, seeds, primary
        self.per_round = per_round_returns(rows, seeds)  # one (seeds,) array of mean-over-clients returns a round
        self.last_row = rows[-1] if rows else None
        self._log = folder.metrics_path.open("a") if primary else open(os.devnull, "w")
        try:
            self._writer = _tensorboard(folder.path) if tensorboard and primary else None
        except BaseException:
            self._log.close()
            raise

    def __enter__(self) -> CellRecord:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, rows: list[dict]) -> None:
        """One round's rows, one per seed in seed order."""
        self._log.write("".join(json.dumps(r) + "\n" for r in rows))
        self.per_round.append(np.array([r["eval_return"] for r in rows]))
        self.last_row = rows[0]
        if self._writer is not None:
            for r in rows:
                self._writer.add_scalar(f"eval_return/seed{r['seed']}", r["eval_return"], r["round"] + 1)

    def flush(self) -> None:
        self._log.flush()

    def close(self) -> None:
        self._log.close()
        if self._writer is not None:
            self._writer.close()

    def summary(self, config: Config, run_stats: dict[str, Any]) -> dict:
        """The cell's summary (written to summary.json by the primary process): its final returns, the
        group's `run_stats` (timings, device) and the last round's communication bytes."""
        finals = final_return(np.stack(self.per_round))
        summary = {
            "label": config.label,
            "task": config.task,
            "obs_noise": config.env.obs_noise,
            "final_return_mean": float(finals.mean()),
            "final_return_std": float(finals.std()),
            "final_return_seeds": [float(x) for x in finals],
            "final_window": min(FINAL_WINDOW, config.rounds),
            **run_stats,
            "rounds": config.rounds,
            **{k: self.last_row[k] for k in ("upload_bytes_dense", "upload_bytes_sparse", "download_bytes_dense",
                                             "download_bytes_sparse")},
            "run_dir": str(self.folder.path),
        }
        if self.primary:
            self.folder.write_json("summary.json", summary)
        return summary
