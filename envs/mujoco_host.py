"""MuJoCo C physics on the host for the five MuJoCo tasks (`--env.backend mujoco`).

One task, two physics engines: Brax's environment code (reset distribution, rewards, observations,
termination) runs unchanged in JAX for both; this backend swaps only its physics pipeline
(`pipeline_init`, `pipeline_step`) for MuJoCo's own C engine, called on the host.

- **One host call per env step for the whole batch.** The pipeline is a pure host call
  (`envs.host_call`: `jax.pure_callback` with `vmap_method="broadcast_all"`, less its re-wrapping of the
  arguments as JAX arrays): under the runs and clients vmaps the host receives every client at once
  and steps them in native threads (`mujoco.mj_step` releases the GIL).
- **Stateless as seen from JAX.** The float64 physics state (time, qpos, qvel, act and the solver's
  warm start: `state_spec()`) travels in the JAX state as its raw bits (uint32, twice its length), so the
  host step is a pure function of (state, action, per-client physics): checkpoints, exact resume, batched
  runs and sharding see an ordinary pytree. Sharded over one process's devices, the call takes every
  client of the process; a job of several processes runs these tasks on MJX (the runner says so).
- **The kinematics Brax reads.** After a step, MJX leaves `xpos`, `xquat` and the body velocities from the
  forward pass of the last substep (before its integration), and Brax's rewards and observations read
  them there. The host model carries frame sensors on every body (position, orientation, linear and
  angular velocity of the body frame), which MuJoCo evaluates in that same forward pass.
- **Physics beside the program** (`--td3.update-order sample-first`): `submit` starts a step of the whole
  batch in a thread of its own and returns at once; the program goes on (the learner's update) and
  `collect`, traced where Brax's code calls the pipeline, hands over that step's result. The two calls are
  ordered by data: the update reads `submit`'s ticket (ones) and `collect` reads a value of the update.
  `collect` returns the result of exactly its own arguments: a submitted step of other arguments (never
  collected, e.g. after an error) is dropped and the step computed then.
- **Per-client physics** are per-slot copies of the model whose masses, inertias and frictions are the
  nominal ones times the client's scales, as `envs.mujoco.scaled_system` scales MJX's model.
"""
from __future__ import annotations

import collections
import contextlib
import copy
import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.brax_envs import brax_env, mujoco_warnings_logged
from envs.host_call import host_call

# Brax's model file of each task (brax/envs/assets), loaded as Brax loads it (bodies without joints fused)
MODEL_FILES = {"halfcheetah": "half_cheetah.xml", "hopper": "hopper.xml", "walker2d": "walker2d.xml",
               "ant": "ant.xml", "humanoid": "humanoid.xml"}
_SENSORS = ("FRAMEPOS", "FRAMEQUAT", "FRAMELINVEL", "FRAMEANGVEL")
_PER_BODY = 13  # 3 + 4 + 3 + 3 sensor values per body
# Brax's solver settings live in its System's options, not in its MuJoCo model: they are copied over
_OPTIONS = ("timestep", "impratio", "tolerance", "ls_tolerance", "integrator", "cone", "jacobian", "solver",
            "iterations", "ls_iterations", "disableflags", "enableflags")
# below this many clients the calling thread steps them all: a pool's hand-off (tens of µs) would be a large
# share of a step of a few clients
THREADED_FROM = 16


def state_spec():
    import mujoco

    return mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_WARMSTART


@functools.cache
def host_model(name: str):
    """Brax's model of `name` with frame sensors on every body and the solver options of Brax's MJX task."""
    import mujoco
    from brax.io import mjcf
    from etils import epath

    brax_sys = brax_env(name, "mjx").sys
    path = epath.resource_path("brax") / "envs" / "assets" / MODEL_FILES[name]
    with mujoco_warnings_logged():
        spec = mujoco.MjSpec.from_string(mjcf.fuse_bodies(path.read_text()))
        for b, body in enumerate(spec.bodies[1:], start=1):  # the world body carries no sensors
            body.name = body.name or f"body{b}"  # a sensor names its body; naming one changes nothing else
            for kind in _SENSORS:
                spec.add_sensor(type=getattr(mujoco.mjtSensor, "mjSENS_" + kind), objtype=mujoco.mjtObj.mjOBJ_XBODY,
                                objname=body.name)
        model = spec.compile()
    for field in (f for f in _OPTIONS if hasattr(brax_sys.opt, f)):  # MJX versions differ in what they hold
        value = np.asarray(getattr(brax_sys.opt, field))
        setattr(model.opt, field, type(getattr(model.opt, field))(value.item()))
    return model


class HostPhysics:
    """Batches of one task's physics on the host: slot i (a client of the flattened batch) has its own
    MjData, and its own MjModel once its physics differ from nominal. Calls are serialised by a lock:
    each sets every slot's state first, so results depend only on the arguments."""

    def __init__(self, model, n_frames: int, threads: int | None = None):
        import mujoco

        self.model, self.n_frames = model, n_frames
        self.nstate = mujoco.mj_stateSize(model, state_spec())
        self._slots: list[tuple[object, object]] = []
        self._scales = np.zeros((0, 2))
        self._threads = threads or min(os.cpu_count() or 1, 16)
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._ahead: ThreadPoolExecutor | None = None  # steps submitted ahead of their collection
        self._pending: collections.deque = collections.deque()  # (arguments, future) in submission order
        self.recomputed = 0  # collections that found no submitted step of their arguments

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

    def _call(self, mass, friction, state, ctrl):
        """Steps (ctrl given) or forwards (ctrl None) every slot from `state`."""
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

        with self._lock:
            self._prepare(np.asarray(mass).reshape(n), np.asarray(friction).reshape(n))
            self._each(n, work)
        return out.view(np.uint32), qpos, qvel, sensors.astype(np.float32)


@struct.dataclass
class HostPipelineState:
    """What Brax's task code reads of a pipeline state (`q`, `qd`, `x`, `xd`), and the exact state."""

    q: jax.Array
    qd: jax.Array
    x: object  # brax.base.Transform: body frames (pos, rot), world bodies excluded
    xd: object  # brax.base.Motion: body frame velocities (vel, ang)
    exact: jax.Array  # the float64 physics state (`state_spec()`) as uint32 bits


def _batched(host_fn, cores: tuple[int, ...]):
    """`host_fn` over one flat leading batch axis, called on arrays with any batch shape in front of
    each argument's `cores` trailing dimensions (what `broadcast_all` hands a vmapped callback)."""

    def call(*args):
        arrays = [np.asarray(a) for a in args]
        batch = arrays[0].shape[:arrays[0].ndim - cores[0]]
        flat = [a.reshape((-1, *a.shape[a.ndim - c:])) for a, c in zip(arrays, cores)]
        return tuple(o.reshape(batch + o.shape[1:]) for o in host_fn(*flat))

    return call


class HostPipeline:
    """Brax's `pipeline_init` / `pipeline_step` on `HostPhysics`, for a Brax environment whose task code
    stays as it is. `params` holds the per-client physics of the call being traced (`host_physics_of`)."""

    def __init__(self, physics: HostPhysics):
        self.host = physics
        m = physics.model
        self._bodies = m.nbody - 1
        f32 = lambda *shape: jax.ShapeDtypeStruct(shape, jnp.float32)
        self._shapes = (jax.ShapeDtypeStruct((2 * physics.nstate,), jnp.uint32), f32(m.nq), f32(m.nv),
                        f32(m.nsensordata))
        self.params = None
        self.pending = None  # (ticket, after) of a step submitted ahead, for the step being traced

    def _scales(self, params):
        return params["mass"], params["friction"]

    def _call(self, host_fn, cores, *args):
        bits, q, qd, sensors = host_call(_batched(host_fn, (*cores, 0, 0)), self._shapes, *args,
                                         *self._scales(self.params))
        return self._state(bits, q, qd, sensors)

    def _state(self, bits, q, qd, sensors):
        from brax.base import Motion, Transform

        s = sensors.reshape(self._bodies, _PER_BODY)
        return HostPipelineState(q=q, qd=qd, x=Transform(pos=s[:, 0:3], rot=s[:, 3:7]),
                                 xd=Motion(vel=s[:, 7:10], ang=s[:, 10:13]), exact=bits)

    def init(self, q, qd, act=None, ctrl=None):
        del act, ctrl  # Brax's tasks start at rest
        return self._call(self.host.reset, (1, 1), q, qd)

    def step(self, pipeline_state, action):
        if self.pending is None:
            return self._call(self.host.step, (1, 1), pipeline_state.exact, action)
        return self._call(self.host.collect, (1, 1, 0, 0), pipeline_state.exact, action, *self.pending)

    def submit(self, pipeline_state, action, params):
        """The ticket of `step(pipeline_state, action)` started on the host now (`HostPhysics.submit`)."""
        shape = (jax.ShapeDtypeStruct((), jnp.float32),)
        return host_call(_batched(self.host.submit, (1, 1, 0, 0)), shape, pipeline_state.exact, action,
                         *self._scales(params))[0]


@contextlib.contextmanager
def host_physics_of(pipeline: HostPipeline, params, pending=None):
    """The per-client physics that the host calls traced inside this block pass on; `pending`: (ticket,
    after) of this block's step, submitted ahead (`HostPipeline.submit`), or None."""
    old, pipeline.params, pipeline.pending = (pipeline.params, pipeline.pending), params, pending
    try:
        yield
    finally:
        pipeline.params, pipeline.pending = old


@functools.cache
def host_env(name: str):
    """A copy of Brax's environment of `name` whose physics pipeline is MuJoCo C on the host, and that
    pipeline (to set the physics of each call). One per task."""
    env = copy.copy(brax_env(name, "mjx"))  # shallow: its System is shared, never changed
    pipeline = HostPipeline(HostPhysics(host_model(name), env._n_frames))
    env.pipeline_init, env.pipeline_step = pipeline.init, pipeline.step  # instance attributes shadow Brax's
    return env, pipeline


def host_engine(name: str):
    """(the host environment of `name`, physics(params, pending=None): the context in which its traced
    calls step those per-client physics), as envs.mujoco's engines give them."""
    env, pipeline = host_env(name)
    return env, functools.partial(host_physics_of, pipeline)


def host_submit(name: str, state, action, params) -> jax.Array:
    """Starts on the host the physics of the step of Brax's `state` (its env state) by `action`: the ticket
    to pass, with a value computed after it, as the `pending` of that step (`envs.mujoco`'s task step)."""
    return host_env(name)[1].submit(state.pipeline_state, action, params)
