"""Environments for fdrl_jax: tasks behind one interface (`Task`), made dynamic per client (`DynamicEnv`).

The paper's nine tasks: Pendulum and CartPole in JAX; halfcheetah, hopper, walker2d, ant and humanoid
from Brax (MJX by default); LunarLanderContinuous and BipedalWalkerHardcore through gymnasium on the
host. `gym:<id>` names any other gymnasium environment with a continuous action space.
"""
from __future__ import annotations

from envs.base import Task, TaskUnavailable
from envs.cartpole import CARTPOLE
from envs.dynamic import NOISE_MODES, DynamicEnv, EpisodeState, StepResult
from envs.host import BIPEDALWALKERHARDCORE, LUNARLANDER, HostTask, gymnasium_task
from envs.brax_envs import BACKENDS, HOST_BACKEND
from envs.mujoco import MUJOCO_TASKS, default_backend, make_mujoco_task
from envs.pendulum import PENDULUM

CLASSIC_TASKS = ("cartpole", "pendulum")
HOST_TASKS = ("lunarlander", "bipedalwalkerhardcore")
TASKS: dict[str, Task] = {
    t.name: t for t in (PENDULUM, CARTPOLE, *MUJOCO_TASKS.values(), LUNARLANDER, BIPEDALWALKERHARDCORE)
}
GYM_PREFIX = "gym:"


def is_known_task(name: str) -> bool:
    return name in TASKS or (name.startswith(GYM_PREFIX) and len(name) > len(GYM_PREFIX))


def task_defaults(name: str) -> tuple[int, int, dict]:
    """(communication period N_c, rounds, TD3 settings) of a task, without building it."""
    if name.startswith(GYM_PREFIX):
        return 1000, 100, {}
    t = TASKS[name]
    return t.default_local_steps, t.default_rounds, dict(t.td3_defaults)


def make_task(name: str, backend: str = "mjx") -> Task:
    """The task called `name`: one of TASKS, or `gym:<gymnasium id>`. `backend` picks the physics engine of
    the MuJoCo tasks (envs.BACKENDS, or "auto": `resolve_backend` for one environment)."""
    if name.startswith(GYM_PREFIX):
        return gymnasium_task(name[len(GYM_PREFIX):])
    if name not in TASKS:
        raise ValueError(f"task: unknown task {name!r}; allowed: {', '.join(sorted(TASKS))} or gym:<id>")
    backend = resolve_backend(name, backend)
    if name in MUJOCO_TASKS and backend != "mjx":
        return make_mujoco_task(name, backend)
    return TASKS[name]


def resolve_backend(name: str, backend: str, batch: int = 1) -> str:
    """The physics engine that `backend` names for `batch` environments of task `name`: "auto" is the
    faster one on this JAX platform (envs.mujoco.default_backend); tasks other than MuJoCo's have one."""
    if backend != "auto":
        return backend
    if name not in MUJOCO_TASKS:
        return "mjx"  # unused: the task has its own engine
    import jax

    return default_backend(name, batch, jax.default_backend(), jax.process_count())


def make_env(name: str, env_config, batch: int = 1) -> DynamicEnv:
    """The client environment of a run: the task with the config's heterogeneity, fluctuation and
    observation noise (`env_config`: `fdrl_jax.config.EnvConfig`), on the physics engine for `batch`
    environments stepped together (runs x clients). Builds the simulator now, so a missing one raises
    TaskUnavailable before anything is traced."""
    task = make_task(name, resolve_backend(name, env_config.backend, batch))
    physics = env_config.physics
    varied = None if physics == "auto" else () if physics == "none" else tuple(p.strip() for p in physics.split(","))
    env = DynamicEnv(task, env_config.spread, env_config.fluctuation, env_config.obs_noise,
                     env_config.noise_mode, env_config.noise_features, varied)
    task.prepare()
    return env


__all__ = ["Task", "TaskUnavailable", "HostTask", "DynamicEnv", "EpisodeState", "StepResult", "TASKS",
           "CLASSIC_TASKS", "HOST_TASKS", "MUJOCO_TASKS", "NOISE_MODES", "BACKENDS", "make_task", "make_env",
           "is_known_task", "task_defaults", "resolve_backend", "default_backend", "HOST_BACKEND"]
