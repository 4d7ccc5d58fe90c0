"""The paper's five MuJoCo tasks from Brax behind the `Task` interface, on MJX or on MuJoCo C on the host
(`envs.mujoco_host`; `default_backend` picks the faster for a batch). Brax's environments themselves
are loaded by `envs.brax_envs`.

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

import jax

from envs.base import Task
from envs.brax_envs import HOST_BACKEND, SPECS, brax_env
from envs.mujoco_host import host_engine, host_submit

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


def _engine(name: str, backend: str):
    """(Brax's environment of the task on `backend`'s physics, physics(params, pending=None): a context in
    which the calls traced inside step that one client's physics, the step's `pending` (host physics only,
    `Task.submit`) collected): the one interface of both engines."""
    if backend == HOST_BACKEND:
        return host_engine(name)
    return brax_env(name, backend), lambda params, pending=None: contextlib.nullcontext()


@contextlib.contextmanager
def _env_with_physics(name: str, backend: str, params, pending=None):
    """Brax's environment of the task, its physics those of one client for the calls traced inside."""
    env, physics = _engine(name, backend)
    with _with_system(env, scaled_system(env.sys, params)) as e, physics(params, pending):
        yield e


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
    def step(state, action, params, pending=None):
        with _env_with_physics(name, backend, params, pending) as env:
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
        prepare=lambda: _engine(name, backend),
        costly_reset=True,
        terminates=name != "halfcheetah",
        host_physics=backend == HOST_BACKEND,
        submit=functools.partial(host_submit, name) if backend == HOST_BACKEND else None,
    )


MUJOCO_TASKS = {name: make_mujoco_task(name) for name in SPECS}

