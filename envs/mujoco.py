"""The paper's five MuJoCo tasks from Brax, MJX backend by default, behind the `Task` interface.

The Brax environment is built lazily (loading the model takes a second or two) and only its pure
`reset`/`step` are used: the time limit (1000 steps), auto-reset and observation noise come from
`envs.dynamic.DynamicEnv`, termination (unhealthy hopper, walker, ant, humanoid) from Brax.

Per-client physics are scales of the MJX model's JAX fields, applied to the system inside the traced
step, so clients (a vmapped axis) each get their own dynamics with one compiled program:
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
# "brax": each task's own solver settings, as Brax ships them. "fast": Newton with 1 iteration and 4
# line-search iterations on every task, the settings Brax itself uses for ant and humanoid on MJX. The
# planar tasks' MJCF defaults (4 iterations, up to 50 line-search steps) run as device-side while loops
# that wait for the slowest client: 5-10x slower per step (BENCHMARKS.md). "fast" changes the contact
# forces: joint angles stay close, velocities do not (tests/test_mujoco.py). Opt-in, not the paper's.
SOLVERS = ("brax", "fast")
# name -> (Brax name, observation size, action size), as Brax's defaults give them (checked by a test)
SPECS = {
    "halfcheetah": ("halfcheetah", 17, 6),
    "hopper": ("hopper", 11, 3),
    "walker2d": ("walker2d", 17, 6),
    "ant": ("ant", 27, 8),
    "humanoid": ("humanoid", 244, 17),
}
# "auto": the faster engine for a batch of B environments stepped together (runs x clients). On a CPU, MuJoCo C
# at every B. On a GPU, MuJoCo C up to the B below and MJX beyond: the crossovers of `fdrl bench-envs
# --backend mjx,mujoco` (BENCHMARKS.md), ms per step of the whole batch, MJX / C on the host's 16 threads:
#   task          B=5          B=128        B=2048
#   (measured rows in BENCHMARKS.md)
HOST_UP_TO = {"halfcheetah": 1 << 30, "hopper": 1 << 30, "walker2d": 1 << 30, "ant": 64, "humanoid": 16}
NOMINAL = {"mass": 1.0, "friction": 1.0}
MUJOCO_TD3 = {"warmup_steps": 10_000}  # TD3's start steps on MuJoCo (Fujimoto et al.): one round here


def default_backend(name: str, batch: int, platform: str) -> str:
    """The faster physics engine for `batch` environments of `name` on JAX platform `platform`."""
    if platform == "cpu" or batch <= HOST_UP_TO[name]:
        return HOST_BACKEND
    return "mjx"


@functools.cache
def brax_env(name: str, backend: str = "mjx", solver: str = "brax"):
    """The Brax environment (cached: one per task, Brax pipeline and solver)."""
    if backend not in BACKENDS or backend == HOST_BACKEND:
        raise ValueError(f"env.backend: got {backend!r}; allowed: {', '.join(BACKENDS)}")
    try:
        with _prints_logged():  # mujoco.mjx prints two lines about its optional warp backend on import
            from brax import envs
    except ImportError as e:  # pragma: no cover - brax is a dependency
        raise TaskUnavailable(name, "needs Brax and MuJoCo MJX: pip install brax mujoco-mjx") from e
    # built concretely even when first asked for inside a trace: it is cached and outlives that trace
    if solver not in SOLVERS:
        raise ValueError(f"env.solver: got {solver!r}; allowed: {', '.join(SOLVERS)}")
    with jax.ensure_compile_time_eval(), _mujoco_warnings_logged():
        env = envs.get_environment(SPECS[name][0], backend=backend)
        if solver == "fast" and backend == "mjx":
            import mujoco

            env.sys = env.sys.tree_replace({
                "opt.solver": mujoco.mjtSolver.mjSOL_NEWTON, "opt.iterations": 1, "opt.ls_iterations": 4,
            })
        return env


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
def _env_with_physics(name: str, backend: str, solver: str, params):
    """Brax's environment of the task, its physics those of one client for the calls traced inside."""
    if backend == HOST_BACKEND:
        from envs.mujoco_host import host_env, host_physics_of

        env, pipeline = host_env(name, solver)
        with _with_system(env, scaled_system(env.sys, params)) as e, host_physics_of(pipeline, params):
            yield e
    else:
        env = brax_env(name, backend, solver)
        with _with_system(env, scaled_system(env.sys, params)) as e:
            yield e


def _prepare(name: str, backend: str, solver: str):
    if backend == HOST_BACKEND:
        from envs.mujoco_host import host_env

        return host_env(name, solver)
    return brax_env(name, backend, solver)


def make_mujoco_task(name: str, backend: str = "mjx", solver: str = "brax") -> Task:
    _, obs_dim, act_dim = SPECS[name]

    # Inner jits: JAX traces MJX once per input shape and reuses the jaxpr at every call site (the
    # round calls reset and step in several places), which halves the time spent tracing.
    @jax.jit
    def reset(key, params):
        with _env_with_physics(name, backend, solver, params) as env:
            return env.reset(key)

    def observe(state, params):
        del params
        return state.obs

    @jax.jit
    def step(state, action, params):
        with _env_with_physics(name, backend, solver, params) as env:
            new = env.step(state, action)
        # Brax's wrappers keep the episode's bookkeeping in `info`; the bare env's `done` is termination.
        return new, new.reward, new.done > 0

    return Task(
        name=name + ("" if backend == "mjx" else f"-{backend}") + ("" if solver == "brax" else f"-{solver}"),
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
        prepare=lambda: _prepare(name, backend, solver),
        costly_reset=True,
    )


MUJOCO_TASKS = {name: make_mujoco_task(name) for name in SPECS}

