"""What lets a deployed run go on after its ServerApp, its SuperLink or a SuperNode dies.

- **The server's state after each committed round**, in the run's `out` folder (`server.npz`): the round
  to run next, the server state and global payload (`fdrl_jax.flower.codec`'s arrays), the last round's row
  of metrics still waiting for its evaluation returns, the run's ID and its flags. It is written to a
  temporary file and renamed over the last one, so a crash mid-write keeps the last good state.
- **Each client's state after each message, on its own machine**, where the run config names a folder
  (`client-state`): `<folder>/<run ID>/client-<index>-round-<r>.npz`, the last two rounds kept (the server
  may die after a client answered round r but before committing it: the continued run resends round r).

A continued run (`resume = true`) starts from the server's state: it resends the round it had not
committed. A client that finds its state of the round before restores it, and the run then goes on as
if never stopped; one that does not (another machine, no `client-state`) starts from the global model
with a fresh agent's optimizer state, an empty replay buffer and the run's initial keys for its
environment and exploration.
"""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from fdrl_jax.flower.codec import decode, encode_parts, part_of

SERVER_FILE = "server.npz"
KEEP_ROUNDS = 2


class ContinuationError(RuntimeError):
    """A saved state that cannot continue this run: another run's flags, a damaged file."""


class ServerCheckpoint(NamedTuple):
    """The server after committing round `next_round - 1`."""

    next_round: int
    server: Any
    global_payload: dict
    row: dict | None  # round next_round - 1's metrics, which its evaluation returns complete
    run_id: str


def new_run_id() -> str:
    return secrets.token_hex(8)


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """`np.savez` to a temporary file beside `path`, renamed over it: a crash mid-write keeps the old file."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def save_server(out: Path, state: ServerCheckpoint, flags: str) -> None:
    arrays = {**encode_parts({"global": state.global_payload, "server": state.server}),
              "meta": np.array(json.dumps({"next_round": state.next_round, "row": state.row,
                                           "run_id": state.run_id, "flags": flags}))}
    save_arrays(out / SERVER_FILE, arrays)


def load_server(out: Path, server_like: Any, global_like: dict, flags: str) -> ServerCheckpoint:
    """The server state saved in `out`; ContinuationError if it is another run's or cannot be read."""
    path = out / SERVER_FILE
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = dict(f)
        meta = json.loads(str(arrays.pop("meta")))
        server = decode(part_of(arrays, "server"), server_like)
        global_payload = decode(part_of(arrays, "global"), global_like)
    except (OSError, ValueError, KeyError) as err:
        raise ContinuationError(f"{path} cannot be read ({type(err).__name__}: {err})") from None
    if meta["flags"] != flags:
        raise ContinuationError(f"{path} is the state of a run with flags {meta['flags']!r}, not {flags!r}; "
                                "continue it with its own flags, or give another 'out'")
    return ServerCheckpoint(int(meta["next_round"]), server, global_payload, meta["row"], str(meta["run_id"]))


def _client_path(folder: Path, run_id: str, index: int, round_index: int) -> Path:
    return folder / run_id / f"client-{index}-round-{round_index}.npz"


def save_client(folder: Path, run_id: str, index: int, round_index: int, saved: dict[str, np.ndarray]) -> None:
    """Client `index`'s state after its message of round `round_index`; rounds older than the last
    KEEP_ROUNDS are removed."""
    path = _client_path(folder, run_id, index, round_index)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_arrays(path, saved)
    _client_path(folder, run_id, index, round_index - KEEP_ROUNDS).unlink(missing_ok=True)


def load_client(folder: Path, run_id: str, index: int, round_index: int) -> dict[str, np.ndarray] | None:
    """Client `index`'s state after round `round_index`, or None where it was not kept (or is damaged)."""
    try:
        with np.load(_client_path(folder, run_id, index, round_index), allow_pickle=False) as f:
            return dict(f)
    except (OSError, ValueError):
        return None
