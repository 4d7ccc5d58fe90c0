"""Run folders: one folder per run (a cell: one configuration, all its seeds), and what it holds.

    <out>/<cell>/config.json     resolved config, strategy choices, library/JAX versions, device, sparsity
    <out>/<cell>/metrics.jsonl   one line per round and seed
    <out>/<cell>/summary.json    final returns and timings; written last, so it marks a finished run
    <out>/<cell>/checkpoint/     orbax checkpoints of the cell's runs (with --checkpoint-every)

A cell is finished when its summary exists and its recorded config equals the one asked for; a
finished cell is skipped unless forced.

The order of a run's writes, and why a kill (SIGKILL included) after any of them leaves a folder that
`--resume` continues, or a plain rerun starts, to the rows of a run never killed (tests/test_kills.py):

1. The cell's folder and its lock file, held from here to the group's end (experiments.folder_lock), and
   its empty checkpoint folder where checkpoints are kept: a folder with nothing recorded is not a
   started run (`RunFolder.started`), and neither the lock nor an empty checkpoint folder is foreign.
2. summary.json removed (a forced or resumed cell): without it the cell is unfinished, so continued.
3. config.json, to a temporary file renamed over it: the old file or the new, never half of one; a
   temporary left by a kill is ignored (`is_temporary`).
4. metrics.jsonl cut to the resume point, the same way, then opened for appending.
5. Per chunk, its rows (one line per round and seed, flushed at the chunk's end), then its checkpoints
   when due. A line cut short has no newline and is not a row; rows past the newest checkpoint are
   dropped by the resume and recorded again; orbax makes a checkpoint visible by a rename once written,
   and removes the oldest after it (a removal cut short leaves an unreadable older one, which a restore
   falls back past only when the newer are unreadable too). Rows with no checkpoint yet are run again
   from the first round by `--resume`, which records the same rows.
6. summary.json, as in 3, last: it marks the run finished.

In a group of batched cells each cell's steps are these; a kill between two cells' summaries leaves the
rest of the group to resume alone, with the state layout its checkpoint was saved with (`noise_leaf`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

FINAL_WINDOW = 10  # the paper's final return: mean over the last 10 rounds
LOCK_FILE = ".lock"  # held by the process writing the folder (experiments.folder_lock)


def write_text(path: str | Path, text: str) -> None:
    """Written to a temporary file beside it and renamed, so a crash or Ctrl-C never leaves half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def saved_rounds(folder: str | Path) -> list[int]:
    """The rounds of the checkpoints in `folder` (orbax's step folders), read without opening a manager,
    which would create the folder."""
    folder = Path(folder)
    return sorted(int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit()) if folder.is_dir() else []


def is_temporary(path: Path) -> bool:
    """A file `write_text` was writing when its process died."""
    return path.name.startswith(".") and path.name.endswith(".tmp")


def write_json(path: str | Path, data: Any) -> None:
    write_text(path, json.dumps(data, indent=2))


def tensorboard_missing() -> str | None:
    """Why `--tensorboard` cannot write its event files (tensorboardX does not import), or None."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        return "needs tensorboardX: pip install -e '.[tensorboard]' in the fdrl_jax checkout"
    return None


def safe_name(name: str) -> str:
    """A run's folder name: one path component, not hidden, and distinct names never share a folder.
    Letters (any script), digits and `._+-` are kept; every other character, `%` itself and leading dots
    are percent-encoded (UTF-8), so that `--name ..` cannot write into the folder above the runs."""
    body = name.lstrip(".")
    head = "%2E" * (len(name) - len(body))
    return head + "".join(c if c.isalnum() or c in "._+-" else _percent(c) for c in body)


NAME_BYTES = 255  # the longest file name of common file systems (ext4, APFS, NTFS)


def name_error(name: str) -> str | None:
    """Why `name` cannot name a run folder, or None."""
    if not name:
        return "name: expected a non-empty run name (an empty one would be the output folder itself)"
    if len(safe_name(name).encode()) > NAME_BYTES:
        return (f"name: {name[:40]!r}... is {len(safe_name(name).encode())} bytes as a folder name; "
                f"allowed: at most {NAME_BYTES} (UTF-8; characters other than letters, digits and ._+- count thrice)")
    return None


def _percent(c: str) -> str:
    return "".join(f"%{b:02X}" for b in c.encode("utf-8", "surrogatepass"))


def final_return(per_round: np.ndarray) -> np.ndarray:
    """(rounds, seeds) mean-over-clients returns -> (seeds,) final returns."""
    return per_round[-FINAL_WINDOW:].mean(axis=0)


def same_config(recorded: dict, current: dict, defaults: dict | None = None,
                ignore: tuple[str, ...] = ("chunk_rounds",)) -> bool:
    """Whether a run folder's recorded config is `current`: a field that the record lacks (one added to the
    config since the run was made) counts as the same where `current` holds its default, the behaviour of
    the code that wrote the record. `defaults`: the config's defaults (`Config()`'s) at this level.
    `ignore`: fields of this level that may differ; `chunk_rounds` is how the rounds are cut into calls,
    not what they compute (a run resumes at any round)."""
    if defaults is None:
        from fdrl_jax.config import Config

        defaults = Config().to_dict()
    for key in (set(recorded) | set(current)) - set(ignore):
        if key not in recorded:
            if key not in defaults or current[key] != defaults[key]:
                return False
        elif isinstance(recorded[key], dict) and isinstance(current.get(key), dict):
            if not same_config(recorded[key], current[key], defaults.get(key) or {}, ()):
                return False
        elif recorded[key] != current.get(key, object()):
            return False
    return True


class RunFolder:
    def __init__(self, path: Path):
        self.path = Path(path)

    @property
    def summary_path(self) -> Path:
        return self.path / "summary.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint"

    def _recorded(self, key: str, kind: type) -> Any:
        """Field `key` of the folder's config.json when it is a `kind`; None when missing or unreadable."""
        try:
            meta = json.loads((self.path / "config.json").read_text())
        except (OSError, ValueError):
            return None
        value = meta.get(key) if isinstance(meta, dict) else None
        return value if isinstance(value, kind) else None

    def recorded_config(self) -> dict | None:
        return self._recorded("config", dict)

    def recorded_noise_leaf(self) -> bool:
        """Whether the run's saved state holds psi as a leaf (it was batched with other noise levels)."""
        return self._recorded("noise_leaf", bool) is True

    def recorded_name(self) -> str | None:
        """The run name that made this folder (older folders do not record it)."""
        return self._recorded("name", str)

    def finished(self, config: dict) -> bool:
        recorded = self.recorded_config()
        return self.summary_path.exists() and recorded is not None and same_config(recorded, config)

    def started(self) -> bool:
        """Something a rerun would lose: a round recorded or a checkpoint saved (an empty log or checkpoint
        folder, as a run killed before its first round leaves them, is not)."""
        return bool(self.rows()) or bool(saved_rounds(self.checkpoint_path))

    def foreign_files(self) -> bool:
        """Whether the folder holds files but no readable config.json of a run. What a run killed before
        its config.json was written leaves does not count: its half-written temporary files, its lock
        file, and the empty checkpoint folder that opening its checkpoints makes."""
        if not self.path.is_dir() or self.recorded_config() is not None:
            return False
        ours = lambda p: is_temporary(p) or p.name == LOCK_FILE or (
            p == self.checkpoint_path and p.is_dir() and not any(p.iterdir()))
        return any(not ours(p) for p in self.path.iterdir())

    def summary(self) -> dict:
        return json.loads(self.summary_path.read_text())

    def write_json(self, name: str, data: Any) -> None:
        write_json(self.path / name, data)

    def rows(self, before_round: int | None = None) -> list[dict]:
        """The recorded rows (of the rounds before `before_round`). A last line without its newline is a
        row cut short by a kill and is not one."""
        if not self.metrics_path.exists():
            return []
        lines = self.metrics_path.read_text().split("\n")[:-1]  # what follows the last newline is partial
        rows = [json.loads(line) for line in lines if line.strip()]
        return [r for r in rows if before_round is None or r["round"] < before_round]

    def truncate_rows(self, before_round: int) -> list[dict]:
        """Keep the rows of the rounds before `before_round` (a resume point); returns them."""
        rows = self.rows(before_round)
        write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in rows))
        return rows


def per_round_returns(rows: list[dict], seeds: int) -> list[np.ndarray]:
    """Rows -> one (seeds,) array of mean-over-clients returns per round, in round order."""
    by_round: dict[int, np.ndarray] = {}
    for r in rows:
        by_round.setdefault(r["round"], np.zeros(seeds))[r["seed"]] = r["eval_return"]
    return [by_round[k] for k in sorted(by_round)]
