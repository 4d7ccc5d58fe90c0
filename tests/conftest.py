"""Settings every test process shares: the xdist workers and the subprocesses they start inherit them.

The suite's cost is XLA compiling on a 2-core machine, not running, so tests compile at LLVM's lowest
optimisation level (`JAX_DISABLE_MOST_OPTIMIZATIONS`: XLA's HLO passes still run, so the HLO that the
copy-counting tests read is unchanged) and identical programs compile once per session through a
compilation cache made fresh for this session and deleted after it (nothing is kept between runs).
"""
import os
import shutil
import tempfile

# Tests compare numbers on the CPU; keep XLA from grabbing every core per worker.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:  # the first process of the session (pytest itself) makes it; its workers inherit the path
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="fdrl-test-xla-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the session's own process, after its workers
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
