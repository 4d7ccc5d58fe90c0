"""Dynamic, heterogeneous client environments: time limit, auto-reset and per-client physics.

Each client k draws a centre scale c_k ~ U(1 - spread, 1 + spread) per varied parameter (heterogeneous
across clients). At every episode reset the episode's scale is re-drawn as
clip(c_k + U(-fluctuation, fluctuation), 1 - spread, 1 + spread) (dynamic within a client), so every
value stays within ±spread of nominal. `spread = fluctuation = 0` is the nominal task.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from envs.base import Params, PhysicsState, Task


@struct.dataclass
class EpisodeState:
    physics: PhysicsState
    params: Params  # this episode's physical parameters
    t: jax.Array  # steps taken in this episode
    obs: jax.Array  # the observation the policy acts on


@struct.dataclass
class StepResult:
    """One transition. `next_obs` is the true successor (before any auto-reset)."""

    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array


@dataclass(frozen=True)
class DynamicEnv:
    task: Task
    spread: float = 0.5
    fluctuation: float = 0.1

    @property
    def obs_dim(self) -> int:
        return self.task.obs_dim

    @property
    def act_dim(self) -> int:
        return self.task.act_dim

    @property
    def max_action(self) -> float:
        return self.task.max_action

    @property
    def max_episode_steps(self) -> int:
        return self.task.max_episode_steps

    def sample_centre(self, key: jax.Array) -> Params:
        """A client's centre scales, one per varied parameter."""
        keys = jax.random.split(key, len(self.task.varied))
        return {
            name: jax.random.uniform(k, (), minval=1 - self.spread, maxval=1 + self.spread)
            for name, k in zip(self.task.varied, keys)
        }

    def episode_params(self, key: jax.Array, centre: Params) -> Params:
        keys = jax.random.split(key, len(self.task.varied))
        params = {n: jnp.asarray(v, jnp.result_type(float)) for n, v in self.task.nominal.items()}
        for name, k in zip(self.task.varied, keys):
            jitter = jax.random.uniform(k, (), minval=-self.fluctuation, maxval=self.fluctuation)
            scale = jnp.clip(centre[name] + jitter, 1 - self.spread, 1 + self.spread)
            params[name] = params[name] * scale
        return params

    def reset(self, key: jax.Array, centre: Params) -> EpisodeState:
        kp, kr = jax.random.split(key)
        params = self.episode_params(kp, centre)
        physics = self.task.reset(kr, params)
        return EpisodeState(physics, params, jnp.zeros((), jnp.int32), self.task.observe(physics, params))

    def step(
        self, key: jax.Array, state: EpisodeState, action: jax.Array, centre: Params
    ) -> tuple[EpisodeState, StepResult]:
        """Step, then auto-reset (with freshly drawn physics) when the episode terminated or hit its
        time limit. Truncation is reported apart from termination so that learners bootstrap on it."""
        physics, reward, terminated = self.task.step(state.physics, action, state.params)
        next_obs = self.task.observe(physics, state.params)
        t = state.t + 1
        truncated = (t >= self.task.max_episode_steps) & ~terminated
        done = terminated | truncated
        fresh = self.reset(key, centre)
        cont = EpisodeState(physics, state.params, t, next_obs)
        new_state = jax.tree.map(lambda f, c: jnp.where(done, f, c), fresh, cont)
        return new_state, StepResult(reward, next_obs, terminated, truncated)
