"""Environments for fdrl_jax: pure-JAX tasks behind one interface, made dynamic per client."""
from envs.base import Task
from envs.cartpole import CARTPOLE
from envs.dynamic import DynamicEnv, EpisodeState, StepResult
from envs.pendulum import PENDULUM

TASKS: dict[str, Task] = {t.name: t for t in (PENDULUM, CARTPOLE)}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"task: unknown task {name!r}; allowed: {', '.join(sorted(TASKS))}") from None


__all__ = ["Task", "DynamicEnv", "EpisodeState", "StepResult", "TASKS", "make_task"]
