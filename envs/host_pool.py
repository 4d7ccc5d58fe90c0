"""Host-side gymnasium environments by handle, stepped in this process or spread over worker processes
(`Workers`, which also step MuJoCo C's physics: `envs.mujoco_physics`).

A host task's environments (Box2D's, or any gymnasium id) are Python objects that JAX cannot hold: the
program holds an int32 handle per environment and, at every env step, hands the host the whole batch of
runs x clients at once (`envs.host`). Box2D and gymnasium's Python hold the GIL, so threads would step
them one after the other; `EnvPool` spreads them over worker processes instead (`set_host_workers`),
environment `h` living in worker `h % workers` for its whole life. Each environment sees the same calls
in the same order wherever it lives, so the results are the same bits with or without workers.

Where an environment lives is decided when it is made: "auto" (the default) puts a new batch in workers
only where it holds at least `AUTO_FROM` environments and the machine has cores to spare, since a
worker's start and its hand-offs (tens of µs each) would cost more than a few environments' steps.
"""
from __future__ import annotations

import atexit
import contextlib
import functools
import multiprocessing
import multiprocessing.util  # its exit handler first, so that the pools' (registered later) run before it
import os
import pickle
import signal
import sys
import threading
import time
import traceback
import warnings
from typing import Any, Callable, Mapping

import numpy as np

AUTO_FROM = 16  # environments in one call from which "auto" starts workers
AUTO_PER_WORKER = 4  # and about this many environments per worker, at most one worker per spare core
MAX_AUTO_WORKERS = 16
MAX_WORKERS = 256  # a count above it is a typo, not a machine
# how long (µs) a worker, and the process waiting for its reply, poll for the next message before they
# sleep: a sleeping core's wake-up can cost more than a step of a few environments. Off (0) unless set,
# until timed on the machines it is for (benchmarks/gpu_mujoco.sh workers, SPINS)
def _spin_us(text: str) -> float:
    try:
        value = float(text or 0)
    except ValueError:
        value = -1.0
    if not 0 <= value < float("inf"):
        warnings.warn(f"FDRL_WORKER_SPIN_US: got {text!r}; allowed: microseconds >= 0; polling off", stacklevel=2)
        return 0.0
    return value


SPIN_US = _spin_us(os.environ.get("FDRL_WORKER_SPIN_US", ""))
_setting: int | str = "auto"


def set_host_workers(workers: int | str) -> None:
    """Where the host environments made from now on live: 0 in this process, N > 0 spread over N worker
    processes, "auto" as the module says. Environments made before stay where they are."""
    global _setting
    if workers != "auto" and (isinstance(workers, bool) or not isinstance(workers, int)
                              or not 0 <= workers <= MAX_WORKERS):
        raise ValueError(f"host_workers: got {workers!r}; allowed: auto or an integer in [0, {MAX_WORKERS}]")
    _setting = workers


@contextlib.contextmanager
def host_workers(workers: int | str):
    """`set_host_workers(workers)` within the block, the setting before it restored after."""
    before = _setting
    set_host_workers(workers)
    try:
        yield
    finally:
        set_host_workers(before)


class WorkerFailure(RuntimeError):
    """A worker process ended or failed; the message's first line names it and what happened."""


def worker_failure(err: Exception) -> str | None:
    """The first line of the WorkerFailure behind `err` (itself, or XLA's error for a host call that
    raised one, whose text holds the traceback), or None where there is none."""
    if isinstance(err, WorkerFailure):
        return str(err).splitlines()[0]
    marker = f"{WorkerFailure.__name__}: "
    return next((line.split(marker, 1)[1] for line in str(err).splitlines() if marker in line), None)


def workers_for(n: int) -> int:
    """The worker processes that the setting now gives a batch of `n` environments."""
    return worker_count(_setting, n)


def worker_count(setting: int | str, n: int) -> int:
    """The worker processes that `setting` gives a batch of `n` new environments."""
    if setting != "auto":
        return int(setting)
    spare = (os.cpu_count() or 1) - 1
    if n < AUTO_FROM or spare < 2:
        return 0
    return min(spare, MAX_AUTO_WORKERS, n // AUTO_PER_WORKER)


class Envs:
    """Environments by handle and the work of `open` and `step` on a batch of them: in this process, or
    in a worker process for the handles it holds. `apply(env, params)` sets an episode's physics before
    its reset."""

    def __init__(self, make: Callable[[], Any], apply: Callable[[Any, Mapping[str, float]], None]):
        self._make, self._apply = make, apply
        self.envs: dict[int, Any] = {}

    def _reset(self, env, seed, params: Mapping[str, float]) -> np.ndarray:
        self._apply(env, params)
        obs, _ = env.reset(seed=int(seed))
        return np.asarray(obs, np.float32)

    def open(self, handles, seeds, params):
        """Resets environment `handles[i]` (made first where it is new) with seed i and the i-th physics."""
        obs = []
        for i, h in enumerate(int(h) for h in handles):
            if h not in self.envs:
                self.envs[h] = self._make()
            obs.append(self._reset(self.envs[h], seeds[i], {k: float(v[i]) for k, v in params.items()}))
        return (np.stack(obs),)

    def step(self, handles, actions, time_up, seeds, next_params):
        """Steps each environment; on termination or time-up resets it with the next episode's physics.
        Returns (reward, next_obs, terminated, truncated, obs after the reset or next_obs), stacked."""
        rows = []
        for i, h in enumerate(int(h) for h in handles):
            env = self.envs[h]
            obs, reward, terminated, truncated, _ = env.step(np.asarray(actions[i], np.float64))
            truncated = bool(truncated or time_up[i]) and not terminated
            next_obs = after = np.asarray(obs, np.float32)
            if terminated or truncated:
                after = self._reset(env, seeds[i], {k: float(v[i]) for k, v in next_params.items()})
            rows.append((np.float32(reward), next_obs, np.bool_(terminated), np.bool_(truncated), after))
        return tuple(np.stack(column) for column in zip(*rows))

    def release(self, handles) -> tuple:
        """Closes the environments `handles` (those still open)."""
        for h in handles:
            env = self.envs.pop(int(h), None)
            if env is not None:
                env.close()
        return ()

    def count(self) -> tuple:
        return (np.array([len(self.envs)]),)

    def close(self) -> None:
        self.release(list(self.envs))


def take(arg, idx: np.ndarray):
    """Rows `idx` of a batched argument: an array, or a dict of arrays (the episode's parameters)."""
    if isinstance(arg, Mapping):
        return {k: np.asarray(v)[idx] for k, v in arg.items()}
    return np.asarray(arg)[idx]


def _module(fn) -> str | None:
    return getattr(getattr(fn, "func", fn), "__module__", None)  # a functools.partial's function's


@contextlib.contextmanager
def _main_unseen():
    """A forkserver child first imports the parent's main script, as a spawned one does: a script without
    an `if __name__ == "__main__":` guard would run again in every worker. A worker needs nothing of it
    (the task's functions are refused where they live there), so it is hidden while the workers start."""
    main = sys.modules["__main__"]
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__spec__ = None
    main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        main.__dict__.pop("__spec__", None)
        main.__dict__.update(saved)


def _await(conn, spin_s: float) -> None:
    """Polls `conn` for up to `spin_s` seconds, until a message is there to read."""
    if spin_s > 0:
        deadline = time.perf_counter() + spin_s
        while not conn.poll(0) and time.perf_counter() < deadline:
            pass


def _serve(conn, factory, spin_s: float = 0.0) -> None:
    """A worker's loop: (operation, arguments) in, the results of that method of `factory()`'s object (or
    the error's traceback) out. Ctrl-C and SIGTERM reach the whole process group: the run's process
    finishes its chunk on them, so its workers keep serving it, and end when it closes them or is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    served = factory()
    while True:
        _await(conn, spin_s)
        try:
            op, args = conn.recv()
        except EOFError:  # the pool's process is gone
            op, args = "close", ()
        if op == "close":
            getattr(served, "close", lambda: None)()
            return
        try:
            conn.send(("ok", getattr(served, op)(*args)))
        except Exception:  # the pool raises it, named, in the program's process
            conn.send(("error", traceback.format_exc()))


class Workers:
    """Worker processes, each serving the object that `factory()` makes in it (`_serve`), forked from a
    forkserver that imported `preload` first. Calls are the caller's to serialise."""

    def __init__(self, factory: Callable[[], Any], preload: str | None, name: str):
        self._factory, self._preload, self._name = factory, preload, name
        self._spin_s = SPIN_US * 1e-6
        self._running: list = []  # (connection, process) each

    def __len__(self) -> int:
        return len(self._running)

    @property
    def processes(self) -> list:
        return [process for _, process in self._running]

    def grow(self, count: int) -> None:
        """Starts workers until `count` are running."""
        if count <= len(self._running):
            return
        ctx = multiprocessing.get_context("forkserver")  # a fork of this multi-threaded process could deadlock
        if self._preload:
            ctx.set_forkserver_preload([self._preload])  # each worker a fork of one that imported it
        if not self._running:  # before multiprocessing's own exit handler, which would wait on them
            atexit.register(self.close)
        with _main_unseen():
            while len(self._running) < count:
                parent, child = ctx.Pipe()
                process = ctx.Process(target=_serve, args=(child, self._factory, self._spin_s), daemon=True,
                                      name="fdrl-" + self._name.replace(" ", "-"))
                process.start()
                child.close()
                self._running.append((parent, process))

    def send(self, w: int, op: str, *args) -> None:
        try:
            self._running[w][0].send((op, args))
        except OSError:  # its end of the pipe is closed
            raise self._failed(self._ended(w)) from None

    def receive(self, w: int):
        conn, process = self._running[w]
        _await(conn, self._spin_s)
        try:
            status, value = conn.recv()
        except (EOFError, OSError):
            raise self._failed(self._ended(w)) from None
        if status == "error":
            raise self._failed(WorkerFailure(f"{self._name} worker {w} failed: {value.strip().splitlines()[-1]}\n"
                                             f"{value}"))
        return value

    def _ended(self, w: int) -> WorkerFailure:
        process = self._running[w][1]
        process.join(1)
        return WorkerFailure(f"{self._name} worker {w} ended (exit code {process.exitcode})")

    def _failed(self, failure: WorkerFailure) -> WorkerFailure:
        """`failure`, after ending every worker: the others' replies to the failed call, unread, would be
        taken for the next call's, and a later call starts new workers."""
        self.close()
        return failure

    def call(self, w: int, op: str, *args):
        self.send(w, op, *args)
        return self.receive(w)

    def close(self) -> None:
        """Ends every worker (each closes what it serves)."""
        for conn, process in self._running:
            try:
                conn.send(("close", ()))
            except OSError:
                pass
            process.join(5)
            if process.is_alive():
                process.kill()
        self._running = []


class EnvPool:
    """A host task's environments. `open` and `step` take one batch (a leading axis on every argument,
    parameters as a dict of such arrays) and return stacked results; a handle < 0 in `open` makes a new
    environment, numbered in the order of the calls and of the batch. Where a new batch's environments
    live (this process, or the workers, started for the first batch that needs them) is decided when they
    are made (`set_host_workers`), and kept."""

    def __init__(self, make: Callable[[], Any], apply: Callable[[Any, Mapping[str, float]], None]):
        self._make, self._apply = make, apply
        self._local = Envs(make, apply)
        self._owner = np.zeros(0, np.int64)  # per handle: its worker, or -1 for this process
        self._workers = Workers(functools.partial(Envs, make, apply), _module(make), "host environment")
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._owner)

    @property
    def workers(self) -> int:
        return len(self._workers)

    def env(self, handle: int):
        """The environment of `handle`, where it lives in this process."""
        return self._local.envs[int(handle)]

    def open(self, handles, seeds, params):
        """(handles, obs): each environment reset, new ones made for handles < 0."""
        with self._lock:
            handles = np.array(handles, np.int32).reshape(-1)
            new = np.flatnonzero(handles < 0)
            handles[new] = len(self._owner) + np.arange(len(new), dtype=np.int32)
            self._owner = np.concatenate([self._owner, self._place(handles[new])])
            return (handles, *self._spread("open", handles, seeds, params))

    def step(self, handles, actions, time_up, seeds, next_params):
        with self._lock:
            return self._spread("step", np.asarray(handles).reshape(-1), actions, time_up, seeds, next_params)

    def release(self, handles) -> None:
        """Closes the environments `handles` where they live, a finished run's (`DynamicEnv.release`); a
        handle is never given again, and one already released is passed over."""
        with self._lock:
            handles = np.unique(np.asarray(handles, np.int64).reshape(-1))
            handles = handles[(handles >= 0) & (handles < len(self._owner))]
            if len(handles):
                self._spread("release", handles)

    def open_count(self) -> int:
        """The environments open, in this process and in the workers."""
        with self._lock:
            counts = [self._local.count()] + [self._workers.call(w, "count") for w in range(len(self._workers))]
        return int(sum(c[0][0] for c in counts))

    def _place(self, new: np.ndarray) -> np.ndarray:
        """The owners of the new handles `new`: the first `count` workers round robin (started where
        fewer are running), where the setting asks for `count` workers for a batch of this size; else
        this process."""
        count = worker_count(_setting, len(new))
        if count == 0 or len(new) == 0:
            return np.full(len(new), -1)
        if count > len(self._workers):
            self._check_importable(count)
            self._workers.grow(count)
        return new.astype(np.int64) % count

    def _check_importable(self, count: int) -> None:
        if "__main__" in {_module(self._make), _module(self._apply)}:
            raise ValueError(f"host_workers: {count} worker processes need the task's make and apply functions "
                             "in a module that they can import, not in the main script; use 0")
        try:
            pickle.dumps((self._make, self._apply))
        except Exception as e:
            raise ValueError(f"host_workers: {count} worker processes need the task's make and apply functions "
                             f"to pickle (module-level functions); they do not ({e}); use 0") from e

    def _spread(self, op: str, handles: np.ndarray, *args) -> tuple:
        """`op` on every handle's environment where it lives; the results in the batch's order."""
        owner = self._owner[handles]
        if np.all(owner < 0):
            return getattr(self._local, op)(handles, *args)
        parts = {w: np.flatnonzero(owner == w) for w in np.unique(owner)}
        for w, idx in parts.items():
            if w >= 0:
                self._workers.send(w, op, handles[idx], *(take(a, idx) for a in args))
        results = None
        for w, idx in parts.items():  # this process's own share first, while the workers step theirs
            part = getattr(self._local, op)(handles[idx], *(take(a, idx) for a in args)) if w < 0 else \
                self._workers.receive(w)
            if results is None:
                results = tuple(np.empty((len(handles), *p.shape[1:]), p.dtype) for p in part)
            for out, p in zip(results, part):
                out[idx] = p
        return results

    def close(self) -> None:
        """Closes every environment and ends the workers; handles start from 0 again."""
        with self._lock:
            self._workers.close()
            self._owner = np.zeros(0, np.int64)
            self._local.close()
