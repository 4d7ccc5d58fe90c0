"""The environment interface: static facts plus pure reset/step functions of explicit physical params.

A task is written for one environment and one parameter set; clients are a vmapped axis over both, so
each client can carry its own physics without recompiling. `params` is a flat dict of float leaves.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import jax

Params = Mapping[str, jax.Array]
PhysicsState = Any


@dataclass(frozen=True, eq=False)
class Task:
    """A JAX task. `reset(key, params) -> state`, `observe(state, params) -> obs`,
    `step(state, action, params) -> (state, reward, terminated)`.

    Compared and hashed by identity (so a task, or a `DynamicEnv` holding it, can be a static argument).
    `varied` names the physical parameters that per-client heterogeneity scales; `nominal` holds every
    parameter at its reference value (gymnasium's defaults for the classic tasks).
    """

    name: str
    obs_dim: int
    act_dim: int
    max_action: float
    max_episode_steps: int
    nominal: Mapping[str, float]
    varied: tuple[str, ...]
    reset: Callable[[jax.Array, Params], PhysicsState]
    observe: Callable[[PhysicsState, Params], jax.Array]
    step: Callable[[PhysicsState, jax.Array, Params], tuple[PhysicsState, jax.Array, jax.Array]]
    default_local_steps: int  # communication period N_c (SCCD's setup for the Gym tasks)
    default_rounds: int
    td3_defaults: Mapping[str, float] = field(default_factory=dict)  # per-task learner settings
    # builds what the task needs outside any trace; raises TaskUnavailable with what to install
    prepare: Callable[[], Any] = lambda: None
    # a reset costs a sizeable share of a step (MJX: a forward pass with its constraint solve), so that a
    # batch of clients is better off skipping it on steps where none of them is done (DynamicEnv.step)
    costly_reset: bool = False
    # its physics run in host callbacks of the compiled program (MuJoCo C): one process steps every client,
    # so it runs in one process (on any number of its devices)
    host_physics: bool = False
    # host physics that can start ahead of their step (MuJoCo C): submit(state, action, params) -> a ticket
    # (ones), and step(state, action, params, (ticket, after)) returns that step's result once `after`, a
    # value the program computes between the two, is there; what it computes there runs beside the physics
    submit: Callable[[PhysicsState, jax.Array, Params], jax.Array] | None = None
    # the whole environment is gymnasium's, stepped on the host (envs/host.py): a checkpoint holds what
    # replays its episodes, not the environment, and it runs on one device
    host: bool = False
    # an episode can end before the time limit (Pendulum's and halfcheetah's never do)
    terminates: bool = True


class TaskUnavailable(RuntimeError):
    """A task whose simulator is not installed; the message says what to install."""

    def __init__(self, task: str, message: str):
        self.task = task
        super().__init__(f"task {task!r} {message}")
