"""MuJoCo C stepping a batch of slots on the host, from NumPy (no JAX): the physics of `--env.backend mujoco`.

Slot i (a client of the flattened batch) has its own MjData, and its own MjModel once its physics differ
from nominal. Every call sets each slot's whole state first, so a result depends only on the call's
arguments, wherever the slot is stepped:

- in worker processes where the host-workers setting gives the batch any (`--host-workers N`: N of them
  for any batch; "auto", the default, from 16 slots on a machine with cores to spare:
  `envs.host_pool.worker_count`), each stepping a contiguous share of the slots in an interpreter of its
  own. The batch's inputs and outputs pass through one block of shared memory (`envs.shared_arrays`),
  each worker told only its share's bounds;
- else below `THREADED_FROM` slots in the calling thread: a hand-off (tens of µs) would be a large share
  of a step of a few slots;
- else in a pool of threads. `mj_step` releases the GIL, but each thread takes it back for its Python
  between the MuJoCo calls, and with many threads every taking-back waits behind the others: on a
  16-core host the pool stays far above MuJoCo's own C threads at hundreds of slots (BENCHMARKS.md,
  "Where the env piece's time goes"). Processes do not share a GIL.
"""
from __future__ import annotations

import atexit
import collections
import copy
import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from envs import host_pool
from envs.shared_arrays import SharedArrays

THREADED_FROM = 16
_OUTPUTS = ("out", "qpos", "qvel", "sensors")  # what `compute` returns, in its order


def state_spec():
    import mujoco

    return mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART


class HostPhysics:
    """Batches of one task's physics on the host (the module says where they are stepped). Calls are
    serialised by a lock."""

    def __init__(self, model, n_frames: int, threads: int | None = None):
        import mujoco

        self.model, self.n_frames = model, n_frames
        self.nstate = mujoco.mj_stateSize(model, state_spec())
        self._slots: list[tuple[object, object]] = []
        self._scales = np.zeros((0, 2))
        self._threads = threads or min(os.cpu_count() or 1, 16)
        self._pool: ThreadPoolExecutor | None = None
        # worker processes, started for the first batch that the setting gives any; each steps its share
        # with the nominal model and one thread
        self._workers = host_pool.Workers(functools.partial(HostPhysics, model, n_frames, 1), __name__,
                                          "MuJoCo physics")
        self._shared: SharedArrays | None = None  # the batch's arrays for the workers (in a worker: attached)
        atexit.register(self.close)  # the workers ended, then the shared block freed
        self._lock = threading.Lock()
        self._ahead: ThreadPoolExecutor | None = None  # steps submitted ahead of their collection
        self._pending: collections.deque = collections.deque()  # (arguments, future) in submission order
        self.recomputed = 0  # collections that found no submitted step of their arguments

    @property
    def threads(self) -> int:
        """The threads that step a batch of at least THREADED_FROM slots where no workers do."""
        return self._threads

    @property
    def workers(self) -> int:
        """The worker processes running (started by the largest batch so far that asked for them)."""
        return len(self._workers)

    def step(self, bits, ctrl, mass, friction):
        """(state bits, ctrl, mass scale, friction scale), each with one leading batch axis ->
        (state bits, qpos, qvel, sensors) after `n_frames` steps with ctrl held."""
        state = np.ascontiguousarray(bits).view(np.float64)
        return self._call(mass, friction, state, np.asarray(ctrl, np.float64))

    def submit(self, bits, ctrl, mass, friction):
        """Starts `step` of these arguments in a thread of its own and returns at once: ones, one per
        slot (the ticket that the program's later computations read, which orders them after this)."""
        args = tuple(np.array(a) for a in (bits, ctrl, mass, friction))  # XLA's buffers live for the call only
        if self._ahead is None:
            self._ahead = ThreadPoolExecutor(1, thread_name_prefix="mujoco-ahead")
        self._pending.append((args, self._ahead.submit(self.step, *args)))
        return (np.ones(len(args[0]), np.float32),)

    def collect(self, bits, ctrl, ticket, after, mass, friction):
        """`step(bits, ctrl, mass, friction)`: the submitted step's result, else (no submitted step of these
        arguments) computed now. `ticket` and `after` only order the call in the program."""
        del ticket, after
        args = (bits, ctrl, mass, friction)
        while self._pending:
            submitted, future = self._pending.popleft()
            result = future.result()
            if all(np.array_equal(a, b) for a, b in zip(submitted, args)):
                return result
        self.recomputed += 1
        return self.step(*args)

    def reset(self, qpos, qvel, mass, friction):
        """A new episode at (qpos, qvel), at rest otherwise (time 0, no activation, no warm start, no
        control), after a forward pass: Brax's `pipeline_init` on MJX."""
        n, (nq, nv) = len(qpos), (self.model.nq, self.model.nv)
        state = np.zeros((n, self.nstate))
        state[:, 1:1 + nq], state[:, 1 + nq:1 + nq + nv] = qpos, qvel  # the spec's order: time, qpos, qvel, ...
        return self._call(mass, friction, state, None)

    def close(self) -> None:
        """Ends the worker processes and frees the shared block (a later batch that asks for workers starts
        new ones)."""
        with self._lock:
            self._workers.close()
            if self._shared is not None:
                self._shared.close()
                self._shared = None

    def _call(self, mass, friction, state, ctrl):
        """Steps (ctrl given) or forwards (ctrl None) every slot from `state`, where the module says."""
        n = len(state)
        mass, friction = np.asarray(mass).reshape(n), np.asarray(friction).reshape(n)
        with self._lock:
            count = min(host_pool.workers_for(n), n)
            if count == 0:
                return self.compute(mass, friction, state, ctrl)
            return self._spread(count, mass, friction, state, ctrl)

    def _spread(self, count: int, mass, friction, state, ctrl):
        """`compute` in `count` workers, each on a contiguous share of the slots."""
        n = len(state)
        shared = self._hold(n).arrays
        shared["mass"][:n], shared["friction"][:n], shared["state"][:n] = mass, friction, state
        if ctrl is not None:
            shared["ctrl"][:n] = ctrl
        self._workers.grow(count)
        bounds = np.linspace(0, n, count + 1).astype(int)
        for w, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            self._workers.send(w, "compute_shared", self._shared.name, self._shared.specs, lo, hi, ctrl is None)
        for w in range(count):
            self._workers.receive(w)
        return tuple(shared[key][:n].copy() for key in _OUTPUTS)  # the block is the next call's

    def _hold(self, n: int) -> SharedArrays:
        """The shared block, made anew where it holds fewer than `n` slots."""
        if self._shared is None or len(self._shared.arrays["mass"]) < n:
            if self._shared is not None:
                self._shared.close()
            m = self.model
            specs = (("mass", (n,), "f8"), ("friction", (n,), "f8"), ("state", (n, self.nstate), "f8"),
                     ("ctrl", (n, m.nu), "f8"), ("out", (n, 2 * self.nstate), "u4"), ("qpos", (n, m.nq), "f4"),
                     ("qvel", (n, m.nv), "f4"), ("sensors", (n, m.nsensordata), "f4"))
            self._shared = SharedArrays(specs)
        return self._shared

    def compute_shared(self, name: str, specs, lo: int, hi: int, forward: bool) -> None:
        """In a worker: `compute` on slots [lo, hi) of the shared block `name`, its results written there."""
        if self._shared is None or self._shared.name != name:
            if self._shared is not None:
                self._shared.close()
            self._shared = SharedArrays(specs, name)
        a = self._shared.arrays
        results = self.compute(a["mass"][lo:hi], a["friction"][lo:hi], a["state"][lo:hi],
                               None if forward else a["ctrl"][lo:hi])
        for key, result in zip(_OUTPUTS, results):
            a[key][lo:hi] = result

    def compute(self, mass, friction, state, ctrl):
        """`_call`'s work on this process's slots: (state bits, qpos, qvel, sensors)."""
        import mujoco

        n, spec = len(state), state_spec()
        out = np.empty_like(state)
        sensors = np.empty((n, self.model.nsensordata))
        qpos, qvel = np.empty((n, self.model.nq), np.float32), np.empty((n, self.model.nv), np.float32)

        def work(lo, hi):
            for i in range(lo, hi):
                model, data = self._slots[i]
                mujoco.mj_setState(model, data, state[i], spec)
                if ctrl is None:
                    data.ctrl[:] = 0.0
                    mujoco.mj_normalizeQuat(model, data.qpos)  # as MJX's forward pass does in place
                    mujoco.mj_forward(model, data)
                else:
                    data.ctrl[:] = ctrl[i]
                    mujoco.mj_step(model, data, self.n_frames)
                mujoco.mj_getState(model, data, out[i], spec)
                sensors[i], qpos[i], qvel[i] = data.sensordata, data.qpos, data.qvel

        self._prepare(mass, friction)
        self._each(n, work)
        return out.view(np.uint32), qpos, qvel, sensors.astype(np.float32)

    def _prepare(self, mass: np.ndarray, friction: np.ndarray) -> None:
        import mujoco

        n = len(mass)
        while len(self._slots) < n:
            self._slots.append((self.model, mujoco.MjData(self.model)))
            self._scales = np.concatenate([self._scales, np.ones((1, 2))])
        scales = np.stack([mass, friction], axis=1).astype(np.float64)
        for i in np.flatnonzero(np.any(scales != self._scales[:n], axis=1)):
            model, data = self._slots[i]
            if model is self.model:
                model = copy.copy(self.model)
            model.body_mass[:] = self.model.body_mass * scales[i, 0]
            model.body_inertia[:] = self.model.body_inertia * scales[i, 0]
            model.geom_friction[:] = self.model.geom_friction * scales[i, 1]
            self._slots[i] = (model, data)
        self._scales[:n] = scales

    def _each(self, n: int, work) -> None:
        if n < THREADED_FROM or self._threads == 1:
            work(0, n)
            return
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="mujoco")
        bounds = np.linspace(0, n, min(self._threads, n) + 1).astype(int)
        list(self._pool.map(work, bounds[:-1], bounds[1:]))
