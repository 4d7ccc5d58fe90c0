"""Host environments spread over worker processes: the same bits as in this process, errors named."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from envs import host_pool
from envs.host import LUNAR_NOMINAL, _apply_lunar, make_lunar_lander
from envs.host_pool import EnvPool, WorkerFailure, set_host_workers, worker_failure
from envs.shared_arrays import SharedArrays


@pytest.fixture(autouse=True)
def _default_setting(monkeypatch):
    monkeypatch.setattr(host_pool, "_setting", "auto")


def _drive(pool: EnvPool, n: int = 5, steps: int = 40) -> list[np.ndarray]:
    """Every array that `n` LunarLanders of differing engines hand back over `steps` steps, with resets
    forced by time-ups every 15 steps besides the landings and crashes of random actions."""
    rng = np.random.default_rng(0)
    params = {k: (v * rng.uniform(0.8, 1.2, n)).astype(np.float32) for k, v in LUNAR_NOMINAL.items()}
    handles, obs = pool.open(np.full(n, -1), np.arange(n), params)
    seen = [handles, obs]
    for t in range(steps):
        actions = rng.uniform(-1, 1, (n, 2)).astype(np.float32)
        seen += pool.step(handles, actions, np.full(n, t % 15 == 14), rng.integers(0, 1000, n), params)
    return seen


def test_workers_step_each_environment_to_the_same_bits_as_this_process():
    local = EnvPool(make_lunar_lander, _apply_lunar)
    expected = _drive(local)
    assert local.workers == 0 and len(local) == 5
    set_host_workers(2)
    spread = EnvPool(make_lunar_lander, _apply_lunar)
    try:
        got = _drive(spread)
        assert spread.workers == 2
        assert any(r.any() for r in got[4::5]) or any(r.any() for r in got[5::5])  # some episode ended
        for a, b in zip(got, expected, strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
        # a second batch of new environments gets the next handles, in the same workers
        params = {k: np.full(3, v) for k, v in LUNAR_NOMINAL.items()}
        handles, _ = spread.open(np.full(3, -1), np.arange(3), params)
        assert handles.tolist() == [5, 6, 7] and spread.workers == 2
        # released environments are closed where they live, once: worker 1 holds 1, 3, 5, 7; worker 0 the rest
        spread.release([1, 3, 6, 3, 42, -1])
        assert spread.open_count() == 5 and spread._workers.call(1, "count")[0].tolist() == [2]
        with pytest.raises(WorkerFailure, match="KeyError: 3"):
            spread.step([3], np.zeros((1, 2), np.float32), [False], [0], params)
        assert spread.workers == 0  # a failure ends every worker: their unread replies would be the next call's
        params = {k: np.full(4, v) for k, v in LUNAR_NOMINAL.items()}
        handles, _ = spread.open(np.full(4, -1), np.arange(4), params)  # new environments, in new workers
        assert handles.tolist() == [8, 9, 10, 11] and spread.workers == 2
        spread._workers.processes[0].kill()  # as the kernel's OOM killer would
        with pytest.raises(WorkerFailure, match=r"^host environment worker 0 ended \(exit code -9\)$"):
            spread.step([8, 10], np.zeros((2, 2), np.float32), [False] * 2, [0] * 2, params)
        assert spread.workers == 0
    finally:
        processes = spread._workers.processes
        spread.close()
    assert not any(p.is_alive() for p in processes)


class _Crashing:
    """An environment whose step fails, as a broken gymnasium install or a bad action could."""

    def reset(self, seed):
        return np.zeros(2), {}

    def step(self, action):
        raise FloatingPointError("the physics blew up")

    def close(self):
        pass


def _crashing():
    return _Crashing()


def _nothing(env, params):
    pass


def test_a_workers_failure_is_raised_here_with_its_traceback_and_an_unpicklable_task_is_refused():
    set_host_workers(1)
    pool = EnvPool(_crashing, _nothing)
    try:
        pool.open(np.full(2, -1), np.arange(2), {})
        with pytest.raises(WorkerFailure) as failed:
            pool.step(np.arange(2), np.zeros((2, 1)), np.zeros(2, bool), np.arange(2), {})
        # its first line says what; the worker's traceback follows
        assert worker_failure(failed.value) == "host environment worker 0 failed: FloatingPointError: the physics blew up"
        assert "in step" in str(failed.value) and "raise FloatingPointError" in str(failed.value)
    finally:
        pool.close()
    with pytest.raises(ValueError, match="host_workers: 1 worker processes need the task's make and apply"):
        EnvPool(lambda: _Crashing(), _nothing).open(np.full(2, -1), np.arange(2), {})
    in_main = lambda env, params: None
    in_main.__module__ = "__main__"  # as a function of a script run as `python script.py` is
    with pytest.raises(ValueError, match="in a module that they can import, not in the main script; use 0"):
        EnvPool(_crashing, in_main).open(np.full(2, -1), np.arange(2), {})


SCRIPT = """
import numpy as np
from envs.host import LUNAR_NOMINAL, _apply_lunar, make_lunar_lander
from envs.host_pool import EnvPool, WorkerFailure, set_host_workers, worker_failure
from envs.shared_arrays import SharedArrays
set_host_workers(2)
pool = EnvPool(make_lunar_lander, _apply_lunar)
handles, _ = pool.open(np.full(4, -1), np.arange(4), {k: np.full(4, v) for k, v in LUNAR_NOMINAL.items()})
print("opened", handles.tolist(), pool.workers)
"""


def test_a_script_without_a_main_guard_starts_workers_once_and_exits(tmp_path):
    # a worker does not run the script again (spawn's habit), and the unclosed pool does not hold the exit
    script = tmp_path / "script.py"
    script.write_text(SCRIPT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).parents[1])
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines() == ["opened [0, 1, 2, 3] 2"]


@pytest.mark.parametrize("bad", [-1, 257, "4", 1.5, True, None])
def test_the_setting_is_auto_or_a_count(bad):
    with pytest.raises(ValueError, match=r"host_workers: got .*; allowed: auto or an integer in \[0, 256\]"):
        set_host_workers(bad)


def test_auto_takes_workers_only_for_large_batches_on_machines_with_cores_to_spare(monkeypatch):
    monkeypatch.setattr(host_pool.os, "cpu_count", lambda: 16)
    assert [host_pool.worker_count("auto", n) for n in (5, 15, 16, 40, 500)] == [0, 0, 4, 10, 15]
    monkeypatch.setattr(host_pool.os, "cpu_count", lambda: 2)
    assert host_pool.worker_count("auto", 500) == 0
    assert host_pool.worker_count(3, 1) == 3 and host_pool.worker_count(0, 500) == 0


def test_shared_arrays_are_one_block_that_others_attach_by_name_and_its_maker_frees():
    specs = (("a", (3,), "f8"), ("b", (2, 5), "u4"), ("empty", (0, 4), "f4"), ("c", (1,), "f4"))
    made = SharedArrays(specs)
    try:
        made.arrays["a"][:] = [1.5, 2.5, 3.5]
        made.arrays["b"][:] = np.arange(10).reshape(2, 5)
        seen = SharedArrays(specs, made.name)
        np.testing.assert_array_equal(seen.arrays["a"], [1.5, 2.5, 3.5])
        seen.arrays["b"][1, 4] = 99
        seen.arrays["c"][0] = -1
        seen.close()  # an attached block stays the maker's
        assert made.arrays["b"][1, 4] == 99 and made.arrays["c"][0] == -1
        np.testing.assert_array_equal(made.arrays["b"].ravel()[:9], np.arange(9))  # no array overlaps another
        assert {k: (a.shape, a.dtype.str[1:]) for k, a in made.arrays.items()} == {k: (s, d) for k, s, d in specs}
        name = made.name
    finally:
        made.close()
    with pytest.raises(FileNotFoundError):
        SharedArrays(specs, name)


@pytest.mark.parametrize("text, expected", [("", 0.0), ("250", 250.0), ("0.5", 0.5), ("abc", 0.0), ("-3", 0.0),
                                            ("inf", 0.0), ("nan", 0.0)])
def test_the_polling_setting_is_microseconds_or_off_with_a_warning(text, expected):
    if expected == 0.0 and text not in ("", "0"):
        with pytest.warns(UserWarning, match=f"FDRL_WORKER_SPIN_US: got '{text}'; allowed: microseconds >= 0"):
            assert host_pool._spin_us(text) == 0.0
    else:
        assert host_pool._spin_us(text) == expected
