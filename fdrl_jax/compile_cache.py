"""JAX's persistent compilation cache, shared by the fdrl processes of a machine: a program compiled once
(a run's chunk, its initial state, its evaluation) is read back by the next process that builds it, such
as a resumed run, a table called again, or the Flower app's processes. JAX writes no program that calls the
host (gymnasium, MuJoCo C), so those compile each time.

    FDRL_COMPILE_CACHE=FOLDER   the cache's folder
    FDRL_COMPILE_CACHE=off      no cache
    otherwise                   JAX_COMPILATION_CACHE_DIR where set (JAX's own setting), else
                                $XDG_CACHE_HOME/fdrl_jax/xla (~/.cache/fdrl_jax/xla)

In a folder of our own (the first or the last), the least recently used programs are removed past
MAX_BYTES: JAX's eviction, where filelock is installed. JAX's eviction reads an access-time file beside each
program and fails every write where one is missing, as it is for the programs that a process without
eviction wrote, so those are given one (`_stamp`) first. A folder that JAX_COMPILATION_CACHE_DIR names is
used as JAX's own settings have it.
"""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

MAX_BYTES = 4 << 30
OFF = ("off", "0", "false", "no")


def folder() -> Path | None:
    """The cache folder that the environment asks for, or None for none."""
    return _chosen()[0]


def _chosen() -> tuple[Path | None, bool]:
    """(the folder, whether it is ours to evict from rather than JAX_COMPILATION_CACHE_DIR's)."""
    asked = os.environ.get("FDRL_COMPILE_CACHE", "").strip()
    if asked.lower() in OFF:
        return None, False
    if asked:
        return Path(asked), True
    if jax_own := os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(jax_own), False
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "fdrl_jax" / "xla", True


def use(every_program: bool = False) -> Path | None:
    """Point JAX at the cache before the first compile; returns its folder, or None where it is off or
    cannot be written (a read-only home: the programs then compile each time, as without a cache).
    `every_program`: also the small programs that compile in under a second (JAX's threshold), for
    processes that build the same few programs again and again (the Flower app)."""
    import jax

    path, ours = _chosen()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    if ours and importlib.util.find_spec("filelock") is not None:  # JAX's eviction needs it
        _stamp(path)
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    if every_program:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path


def _stamp(path: Path) -> None:
    """An access-time file (JAX's format: nanoseconds, 8 bytes little-endian) for each program without
    one, its modification time: written by a process without eviction, it counts as used then."""
    for program in path.glob("*-cache"):
        atime = program.with_name(program.name.removesuffix("-cache") + "-atime")
        try:
            if not atime.exists():
                atime.write_bytes(program.stat().st_mtime_ns.to_bytes(8, "little"))
        except OSError:  # removed meanwhile by another process's eviction
            continue
