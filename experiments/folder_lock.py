"""One writer per run folder: the process that runs a cell holds an advisory lock (flock) on the folder's
`.lock` file from before it touches the folder until the group ends. A second process given the same
cell (the same command in two terminals, two table processes with overlapping `--only`) stops with one
line instead of interleaving rows and checkpoints with the first. The lock goes with its process, a kill
included, so no stale lock is ever left to clear by hand.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

from experiments.cells import RunError
from experiments.run_folder import LOCK_FILE


@contextlib.contextmanager
def locked(folder: Path):
    """Hold `folder`'s lock (making the folder) for the block; RunError where another process holds it."""
    folder.mkdir(parents=True, exist_ok=True)
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            raise RunError(f"{folder} is being written by another fdrl process{f' (pid {holder})' if holder else ''}; "
                           "wait for it to end, or give this one another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock
