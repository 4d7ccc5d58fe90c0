"""Settings every test process shares: the xdist workers and the subprocesses they start inherit them.

The suite's cost is XLA compiling on a 2-core machine, not running, so tests compile at LLVM's lowest
optimisation level (`JAX_DISABLE_MOST_OPTIMIZATIONS`: XLA's HLO passes still run, so the HLO that the
copy-counting tests read is unchanged) and identical programs compile once per session through a
compilation cache made fresh for this session and deleted after it (nothing is kept between runs). A
program's host calls (MuJoCo C, gymnasium) are baked into its HLO, so such a program misses that cache
each time it is built.

The fast tier alone (`-m "not slow"`, what `make test` and CI run) also generates its loops and
elementwise fusions as LLVM IR instead of through XLA's MLIR fusion emitters (`FAST_TIER_FLAGS`): the
largest programs compile in about 0.6 of the time. That code rounds a few values an ulp apart where two
programs compute them in different shapes or orders. The slow tier's bit-for-bit comparisons of such
programs (sample-first against serial, a one-client federation against its client) need XLA's own
code generator, and the fast tests that compare runs of one configuration in other shapes hold the
losses and the update's diagnostics to float32 rounding, the returns bit for bit (test_experiments.py).
"""
import os
import shutil
import tempfile

# Tests compare numbers on the CPU; keep XLA from grabbing every core per worker.
FLAGS = "--xla_cpu_multi_thread_eigen=false"
FAST_TIER_FLAGS = FLAGS + " --xla_cpu_use_fusion_emitters=false"
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:  # the first process of the session (pytest itself) makes it; its workers inherit the path
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="fdrl-test-xla-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")


def pytest_configure(config):
    # before any test module runs JAX (XLA reads its flags once, when the CPU backend starts); workers
    # inherit the session process's choice
    fast_tier = config.option.markexpr.replace(" ", "") == "notslow"
    os.environ.setdefault("XLA_FLAGS", FAST_TIER_FLAGS if fast_tier else FLAGS)


def pytest_unconfigure(config):
    if _OWN_CACHE and not hasattr(config, "workerinput"):  # the session's own process, after its workers
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
