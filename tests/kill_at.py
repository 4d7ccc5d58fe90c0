"""Fault injection: `fdrl` (experiments.cli) dying by SIGKILL at a chosen change it makes on disk.

    python tests/kill_at.py N FOLDER FDRL_ARGS...

runs `fdrl FDRL_ARGS` and kills it just before the Nth change under FOLDER; at a write, after half of
its bytes have reached the file (a row or a file cut short). A change is an open for writing, a write to a
file so opened, a rename, a mkdir, an unlink or a tree's removal. Between two changes the disk does not
change, so killing before each change in turn reaches every state a kill at any moment can leave (what
the C++ of tensorstore writes inside orbax's temporary folders is not seen one by one: orbax commits those
by a rename, which is). `DiskChanges(FOLDER)` records the changes of a run in this process.
"""
from __future__ import annotations

import builtins
import io
import os
import shutil
import signal
import sys
import threading
from pathlib import Path

_WRITE_MODES = set("wax+")


class _Counted:
    """A file opened for writing whose writes are changes."""

    def __init__(self, f, changes: DiskChanges, path: str):
        self._f, self._changes, self._path = f, changes, path

    def write(self, data):
        def half():
            self._f.write(data[:len(data) // 2])
            self._f.flush()

        self._changes.change("write", self._path, before_kill=half)
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __iter__(self):
        return iter(self._f)

    def __enter__(self):
        self._f.__enter__()
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)


class DiskChanges:
    """A context in which every change under `root` is listed in `changes` (as 'what relative/path'); with
    `kill_at` = N, the process SIGKILLs itself before the Nth."""

    _PATCHED = {os: ("replace", "rename", "mkdir", "unlink", "remove", "rmdir"), shutil: ("rmtree",)}

    def __init__(self, root: str | Path, kill_at: int | None = None):
        self.root, self.kill_at = os.path.realpath(root), kill_at
        self.changes: list[str] = []
        self._lock = threading.Lock()
        self._saved: list[tuple[object, str, object]] = []

    def _under(self, path) -> str | None:
        try:
            real = os.path.realpath(os.fspath(path))
        except TypeError:  # a file descriptor
            return None
        return real if real == self.root or real.startswith(self.root + os.sep) else None

    def change(self, what: str, path: str, before_kill=None) -> None:
        with self._lock:
            self.changes.append(f"{what} {os.path.relpath(path, self.root)}")
            due = len(self.changes) == self.kill_at
        if due:
            if before_kill is not None:
                before_kill()
            os.kill(os.getpid(), signal.SIGKILL)

    def _wrap(self, module, name: str):
        real = getattr(module, name)

        def wrapped(path, *args, **kwargs):
            if (where := self._under(path)) is not None:
                self.change(name, where)
            return real(path, *args, **kwargs)

        self._saved.append((module, name, real))
        setattr(module, name, wrapped)

    def _wrap_open(self, module) -> None:
        real = module.open

        def opened(file, mode="r", *args, **kwargs):
            where = self._under(file) if _WRITE_MODES & set(mode) else None
            if where is None:
                return real(file, mode, *args, **kwargs)
            self.change("open", where)
            return _Counted(real(file, mode, *args, **kwargs), self, where)

        self._saved.append((module, "open", real))
        module.open = opened

    def __enter__(self) -> DiskChanges:
        for module, names in self._PATCHED.items():
            for name in names:
                self._wrap(module, name)
        self._wrap_open(builtins)
        self._wrap_open(io)
        return self

    def __exit__(self, *exc) -> None:
        for module, name, real in reversed(self._saved):
            setattr(module, name, real)
        self._saved.clear()


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from experiments.cli import main

    with DiskChanges(sys.argv[2], kill_at=int(sys.argv[1])):
        status = main(sys.argv[3:])
    raise SystemExit(status)
