"""MuJoCo C physics on the host for the five MuJoCo tasks (`--env.backend mujoco`).

One task, two physics engines: Brax's environment code (reset distribution, rewards, observations,
termination) runs unchanged in JAX for both; this backend swaps only its physics pipeline
(`pipeline_init`, `pipeline_step`) for MuJoCo's own C engine, called on the host.

- **One host call per env step for the whole batch.** The pipeline is a pure host call
  (`envs.host_call`: `jax.pure_callback` with `vmap_method="broadcast_all"`, less its re-wrapping of the
  arguments as JAX arrays): under the runs and clients vmaps the host receives every client at once
  and steps them (`envs.mujoco_physics`: in this thread, in worker processes, or in threads).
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
  nominal ones times the client's scales, as `envs.mujoco.scaled_system` scales MJX's model
  (`envs.mujoco_physics.HostPhysics`).
"""
from __future__ import annotations

import contextlib
import copy
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.brax_envs import brax_env, mujoco_warnings_logged
from envs.host_call import host_call
from envs.mujoco_physics import HostPhysics, state_spec

# Brax's model file of each task (brax/envs/assets), loaded as Brax loads it (bodies without joints fused)
MODEL_FILES = {"halfcheetah": "half_cheetah.xml", "hopper": "hopper.xml", "walker2d": "walker2d.xml",
               "ant": "ant.xml", "humanoid": "humanoid.xml"}
_SENSORS = ("FRAMEPOS", "FRAMEQUAT", "FRAMELINVEL", "FRAMEANGVEL")
_PER_BODY = 13  # 3 + 4 + 3 + 3 sensor values per body
# Brax's solver settings live in its System's options, not in its MuJoCo model: they are copied over
_OPTIONS = ("timestep", "impratio", "tolerance", "ls_tolerance", "integrator", "cone", "jacobian", "solver",
            "iterations", "ls_iterations", "disableflags", "enableflags")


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
