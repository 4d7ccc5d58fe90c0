"""The types of the command line's flags and environment variables: each parses one value or refuses it
in one line that says what is allowed (argparse.ArgumentTypeError), before anything runs."""
from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

from fdrl_jax.config import INT_LIMIT, ConfigError


def env_value(name: str, parse: Callable[[str], Any]) -> Any:
    """An environment variable, read as a flag of the same meaning would be; None when unset."""
    if name not in os.environ:
        return None
    try:
        return parse(os.environ[name])
    except argparse.ArgumentTypeError as err:
        raise ConfigError(name, str(err)) from None


def address(text: str) -> str:
    host, colon, port = text.strip().rpartition(":")
    if not colon or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"got {text!r}; expected HOST:PORT with a port in 1..65535")
    return text.strip()


def task_names(text: str) -> list[str]:
    import envs

    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if not envs.is_known_task(t)]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"unknown task {bad[0] if bad else text!r}; "
                                         f"allowed: {', '.join(sorted(envs.TASKS))}")
    return names


def backends(text: str) -> list[str]:
    from envs import BACKENDS

    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in ("auto", *BACKENDS)]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"got {bad[0] if bad else text!r}; allowed: auto, {', '.join(BACKENDS)}")
    return names


def patterns(text: str) -> list[str]:
    patterns = [t.strip() for t in text.split(",") if t.strip()]
    if not patterns:
        raise argparse.ArgumentTypeError(f"expected a comma list of cell-name patterns, got {text!r}")
    return patterns


def _path(text: str, what: str) -> Path:
    if not text.strip() or "\0" in text:
        raise argparse.ArgumentTypeError(f"expected a {what} path, got {text!r}")
    return Path(text)


def _exists(path: Path, text: str) -> bool:
    """Whether `path` exists; a path that the system cannot even look up (a name too long) is refused."""
    try:
        return path.exists()
    except OSError as err:
        raise argparse.ArgumentTypeError(f"{text[:80]!r}: {err.strerror}") from None


def folder(text: str) -> str:
    """A folder that exists or can be made: its nearest existing ancestor is a writable folder. Checked
    before anything runs, so a mistyped --out fails in a line, not after the first chunk."""
    path = _path(text, "folder")
    existing = next(p for p in (path, *path.parents) if _exists(p, text))
    if not existing.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: {existing} is a file, not a folder")
    _refuse_one_run(existing, repr(text))
    if not _writable(existing):
        raise argparse.ArgumentTypeError(f"{text!r}: cannot write in {existing}")
    return text


def runs_folders(text: str) -> list[Path]:
    """A comma list of existing folders that hold run folders (not one run's own folder)."""
    paths = [_path(t.strip(), "folder") for t in text.split(",") if t.strip()]
    if not paths:
        raise argparse.ArgumentTypeError(f"expected a comma list of folders of runs, got {text!r}")
    for path in paths:
        if not (_exists(path, text) and path.is_dir()):
            raise argparse.ArgumentTypeError(f"{str(path)!r} is not a folder")
        _refuse_one_run(path, repr(str(path)))
    return paths


def _refuse_one_run(path: Path, shown: str) -> None:
    """Where a folder of runs is asked for, one run's own folder is refused, with the folder above it."""
    if (path / "config.json").is_file() and (path / "metrics.jsonl").is_file():
        raise argparse.ArgumentTypeError(f"{shown} is one run's folder; name the folder that holds the runs "
                                         f"({path.parent})")


def json_file(text: str) -> str:
    """A new file, in a folder that exists: the rows are written after each measurement, and a file that
    this command did not create is never replaced."""
    path = _path(text, "file")
    if _exists(path, text) or path.is_symlink():
        what = "is a folder; expected a file name such as rows.json" if path.is_dir() else \
            "exists; name a new file (nothing is replaced)"
        raise argparse.ArgumentTypeError(f"{text!r} {what}")
    parent = path.parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: folder {parent} does not exist")
    if not _writable(parent):  # the rows go to a temporary file there, renamed over the file (run_folder.write_json)
        raise argparse.ArgumentTypeError(f"{text!r}: cannot write in {parent}")
    return text


def _writable(folder: Path) -> bool:
    """Whether a file can be made in `folder`: tried, not asked, since os.access says yes to root even on a
    read-only file system."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".fdrl-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(probe)
    return True


def _integer(text: str, low: int) -> int:
    """An integer in [low, 2**31): larger counts overflow on the device."""
    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not low <= value < INT_LIMIT:
        raise argparse.ArgumentTypeError(f"expected an integer in [{low}, 2**31), got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    return _integer(text, 0)


def positive_int(text: str) -> int:
    return _integer(text, 1)


def workers(text: str) -> int | str:
    """auto, or a count of worker processes (envs.host_pool)."""
    if text == "auto":
        return text
    from envs.host_pool import MAX_WORKERS  # the run imports envs anyway; "auto", the default, does not

    try:
        value = int(text)
    except ValueError:
        value = None
    if value is None or not 0 <= value <= MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"expected auto or an integer in [0, {MAX_WORKERS}], got {text!r}")
    return value


def workers_list(text: str) -> list[int | str]:
    try:
        return [workers(t) for t in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected auto or worker counts separated by commas, got {text!r}") from None


def positive_ints(text: str) -> list[int]:
    try:
        return [positive_int(t) for t in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected integers in [1, 2**31) separated by commas, got {text!r}") from None


def platform_error() -> str | None:
    """Why JAX cannot start the platforms that JAX_PLATFORMS names (an unknown name, a plugin that is not
    installed, no such device here), in one line; None when it is unset or they start. It starts JAX's
    backend: a multi-process run asks only after jax.distributed.initialize."""
    named = os.environ.get("JAX_PLATFORMS", "").strip()
    if not named:
        return None
    import jax

    try:
        jax.devices()
    except Exception as err:  # RuntimeError for most; an AssertionError where no backend came up at all
        why = str(err).strip().splitlines()[0].split(" (set JAX_PLATFORMS")[0] if str(err).strip() else \
            type(err).__name__
        return (f"{named!r} names a platform JAX cannot start here ({why[:200]}); unset JAX_PLATFORMS to use "
                "what this machine has, or install the platform's JAX plugin")
    return None
