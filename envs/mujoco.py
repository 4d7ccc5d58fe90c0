"""The paper's five MuJoCo tasks from Brax behind the `Task` interface, on MJX or on MuJoCo C on the host
(`envs.mujoco_host`; `default_backend` picks the faster for a batch).

The Brax environment is built lazily (loading the model takes a second or two) and only its pure
`reset`/`step` are used: the time limit (1000 steps), auto-reset and observation noise come from
`envs.dynamic.DynamicEnv`, termination (unhealthy hopper, walker, ant, humanoid) from Brax.

Per-client physics are scales of the MJX model's JAX fields (on MuJoCo C, of each client's model copy),
applied to the system inside the traced step, so clients (a vmapped axis) each get their own dynamics with one compiled program:
`mass` scales every body's mass and inertia, `friction` every geom's friction coefficients. Neither
varies unless asked for (`DynamicEnv(varied=("mass",))`, `fdrl run --env.physics mass,friction`); the
paper's MuJoCo heterogeneity is observation noise.
"""
from __future__ import annotations

import contextlib
import functools
import io
import logging
import warnings

import jax

from envs.base import Task, TaskUnavailable

# Brax's physics pipelines, and "mujoco": MuJoCo C on the host (envs.mujoco_host), the same model and task code
HOST_BACKEND = "mujoco"
BACKENDS = ("mjx", HOST_BACKEND, "generalized", "positional", "spring")
# Each task keeps Brax's own solver settings. One Newton iteration on the planar tasks (Brax's setting for
# ant and humanoid) left their contact solves unconverged: under bang-bang actions halfcheetah's |obs| grew
# to 188 (28 with Brax's settings) and runs stopped on non-finite losses, so that option is gone; MuJoCo C
# (`--env.backend mujoco`) is the fast engine at small batches.
# name -> (Brax name, observation size, action size), as Brax's defaults give them (checked by a test)
SPECS = {
    "halfcheetah": ("halfcheetah", 17, 6),
    "hopper": ("hopper", 11, 3),
    "walker2d": ("walker2d", 17, 6),
    "ant": ("ant", 27, 8),
    "humanoid": ("humanoid", 244, 17),
}
# "auto": the faster engine for a batch of B environments stepped together (runs x clients): MuJoCo C at
# every B on a CPU; on a GPU, MuJoCo C up to HOST_UP_TO[task] and MJX beyond. The crossovers are read off
# the ms-per-step measurements of both engines in BENCHMARKS.md ("MuJoCo C against MJX").
HOST_UP_TO = {"halfcheetah": 2048, "hopper": 1024, "walker2d": 1024, "ant": 32, "humanoid": 8}
NOMINAL = {"mass": 1.0, "friction": 1.0}
MUJOCO_TD3 = {"warmup_steps": 10_000}  # TD3's start steps on MuJoCo (Fujimoto et al.): one round here


def default_backend(name: str, batch: int, platform: str, processes: int = 1) -> str:
    """The faster physics engine for `batch` environments of `name` on JAX platform `platform`; MJX for a
    job of several processes (MuJoCo C steps every client in one)."""
    if processes > 1:
        return "mjx"
    if platform == "cpu" or batch <= HOST_UP_TO[name]:
        return HOST_BACKEND
    return "mjx"


@functools.cache
def brax_env(name: str, backend: str = "mjx"):
    """The Brax environment (cached: one per task and Brax pipeline)."""
    pipelines = [b for b in BACKENDS if b != HOST_BACKEND]
    if backend not in pipelines:
        raise ValueError(f"env.backend: got {backend!r} for a Brax environment; allowed: {', '.join(pipelines)}")
    try:
        with _prints_logged():  # mujoco.mjx prints two lines about its optional warp backend on import
            from brax import envs
    except ImportError as e:  # pragma: no cover - brax is a dependency
        raise TaskUnavailable(name, "needs Brax and MuJoCo MJX: pip install brax mujoco-mjx") from e
    # built concretely even when first asked for inside a trace: it is cached and outlives that trace
    with jax.ensure_compile_time_eval(), _mujoco_warnings_logged():
        return envs.get_environment(SPECS[name][0], backend=backend)


# What Brax and MuJoCo say while a model is first loaded, none of which a user can act on, goes to this
# logger (INFO) instead of the run's output.
_log = logging.getLogger(__name__)


@contextlib.contextmanager
def _prints_logged():
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            yield
    finally:
        for line in printed.getvalue().splitlines():
            _log.info(line)


@contextlib.contextmanager
def _mujoco_warnings_logged():
    """MuJoCo's compiler warnings go to the logger, not to MUJOCO_LOG.TXT in the working directory
    (MuJoCo's default, which left that file beside every halfcheetah run: Brax's own model sets the
    deprecated settotalmass), and Brax's notice that it is no longer maintained is not shown. The
    previous handler and warning filters are restored."""
    import mujoco

    old = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(lambda message: _log.info("MuJoCo: %s", message))
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Brax System, piplines and environments are not actively", UserWarning)
            yield
    finally:
        mujoco.set_mju_user_warning(old)


def scaled_system(sys, params):
    """The system with per-client physics: masses and inertias times `mass`, frictions times `friction`."""
    return sys.tree_replace({
        "body_mass": sys.body_mass * params["mass"],
        "body_inertia": sys.body_inertia * params["mass"],
        "geom_friction": sys.geom_friction * params["friction"],
    })


@contextlib.contextmanager
def _with_system(env, sys):
    """Brax's environments read `self.sys`; swapping it while tracing makes the system an input of the
    traced step (what Brax's own domain-randomisation wrapper does)."""
    old = env.sys
    env.sys = sys
    try:
        yield env
    finally:
        env.sys = old


@contextlib.contextmanager
def _env_with_physics(name: str, backend: str, params):
    """Brax's environment of the task, its physics those of one client for the calls traced inside."""
    if backend == HOST_BACKEND:
        from envs.mujoco_host import host_env, host_physics_of

        env, pipeline = host_env(name)
        physics = host_physics_of(pipeline, params)
    else:
        env, physics = brax_env(name, backend), contextlib.nullcontext()
    with _with_system(env, scaled_system(env.sys, params)) as e, physics:
        yield e


def _prepare(name: str, backend: str):
    if backend == HOST_BACKEND:
        from envs.mujoco_host import host_env

        return host_env(name)
    return brax_env(name, backend)


def make_mujoco_task(name: str, backend: str = "mjx") -> Task:
    _, obs_dim, act_dim = SPECS[name]

    # Inner jits: JAX traces MJX once per input shape and reuses the jaxpr at every call site (the
    # round calls reset and step in several places), which halves the time spent tracing.
    @jax.jit
    def reset(key, params):
        with _env_with_physics(name, backend, params) as env:
            return env.reset(key)

    def observe(state, params):
        del params
        return state.obs

    @jax.jit
    def step(state, action, params):
        with _env_with_physics(name, backend, params) as env:
            new = env.step(state, action)
        # Brax's wrappers keep the episode's bookkeeping in `info`; the bare env's `done` is termination.
        return new, new.reward, new.done > 0

    return Task(
        name=name + ("" if backend == "mjx" else f"-{backend}"),
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_action=1.0,
        max_episode_steps=1000,
        nominal=NOMINAL,
        varied=(),
        reset=reset,
        observe=observe,
        step=step,
        default_local_steps=10_000,  # the paper: communication every 10,000 steps, 100 rounds
        default_rounds=100,
        td3_defaults=MUJOCO_TD3,
        prepare=lambda: _prepare(name, backend),
        costly_reset=True,
        host_physics=backend == HOST_BACKEND,
    )


MUJOCO_TASKS = {name: make_mujoco_task(name) for name in SPECS}

