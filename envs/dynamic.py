"""Dynamic, heterogeneous client environments: time limit, auto-reset and per-client physics.

Each client k draws a centre scale c_k ~ U(1 - spread, 1 + spread) per varied parameter (heterogeneous
across clients). At every episode reset the episode's scale is re-drawn as
clip(c_k + U(-fluctuation, fluctuation), 1 - spread, 1 + spread) (dynamic within a client), so every
value stays within ±spread of nominal. `spread = fluctuation = 0` is the nominal task.

Observation noise (the paper's MuJoCo setting): every observation the client sees is perturbed by
psi * N(0, I), drawn fresh at every step from the client's own key ("additive"), or psi * N(0, I_m) is
appended as m extra features ("append"). The noise keys are folded out of the step key, so the physics
and reset streams are the same with and without noise: psi = 0 is the clean environment exactly.

Host tasks (`envs.host.HostTask`: gymnasium on the host) keep their state on the host; the physics state
is a handle (with what replays its episode: `envs.host.HostEnv`) and the auto-reset happens on the host
inside the same callback as the step.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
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


NOISE_MODES = ("additive", "append")
_STEP_NOISE, _RESET_NOISE = 1, 2  # fold_in tags: noise streams apart from the physics keys


def _is_episode(x) -> bool:
    return isinstance(x, EpisodeState)


@dataclass(frozen=True)
class DynamicEnv:
    """A task made heterogeneous (per-client centre), dynamic (per-episode re-draw) and noisy.

    `varied`: the physical parameters that vary (None = the task's own `varied`; () = none)."""

    task: Task
    spread: float = 0.5
    fluctuation: float = 0.1
    obs_noise: float = 0.0  # psi
    noise_mode: str = "additive"
    noise_features: int = 0  # m, for "append"
    varied: tuple[str, ...] | None = None
    # psi as a leaf of each client's centre ("obs_noise") instead of a constant, so that runs with different
    # noise levels share one compiled program (the runner sets the leaf per run)
    noise_leaf: bool = False

    def __post_init__(self):
        if self.noise_mode not in NOISE_MODES:
            raise ValueError(f"noise_mode: got {self.noise_mode!r}; allowed: {', '.join(NOISE_MODES)}")
        unknown = set(self.varying) - set(self.task.nominal)
        if unknown:
            raise ValueError(f"physics: {sorted(unknown)} not parameters of {self.task.name}; "
                             f"allowed: {', '.join(sorted(self.task.nominal)) or 'none'}")

    @property
    def varying(self) -> tuple[str, ...]:
        return self.task.varied if self.varied is None else tuple(self.varied)

    @property
    def obs_dim(self) -> int:
        return self.task.obs_dim + (self.noise_features if self.noise_mode == "append" else 0)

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
        """A client's centre scales, one per varied parameter (and psi, with `noise_leaf`)."""
        keys = jax.random.split(key, max(len(self.varying), 1))
        centre = {
            name: jax.random.uniform(k, (), minval=1 - self.spread, maxval=1 + self.spread)
            for name, k in zip(self.varying, keys)
        }
        if self.noise_leaf:
            centre["obs_noise"] = jnp.asarray(self.obs_noise, jnp.result_type(float))
        return centre

    def episode_params(self, key: jax.Array, centre: Params) -> Params:
        keys = jax.random.split(key, max(len(self.varying), 1))
        params = {n: jnp.asarray(v, jnp.result_type(float)) for n, v in self.task.nominal.items()}
        for name, k in zip(self.varying, keys):
            jitter = jax.random.uniform(k, (), minval=-self.fluctuation, maxval=self.fluctuation)
            scale = jnp.clip(centre[name] + jitter, 1 - self.spread, 1 + self.spread)
            params[name] = params[name] * scale
        return params

    def noisy(self, key: jax.Array, obs: jax.Array, centre: Params) -> jax.Array:
        """What the client observes: obs + psi * N(0, I), or obs with psi * N(0, I_m) appended."""
        psi = centre["obs_noise"] if self.noise_leaf else self.obs_noise
        if self.noise_mode == "append":
            if self.noise_features == 0:
                return obs
            return jnp.concatenate([obs, psi * jax.random.normal(key, (self.noise_features,), obs.dtype)])
        if isinstance(psi, (int, float)) and psi == 0:
            return obs
        return obs + psi * jax.random.normal(key, obs.shape, obs.dtype)

    def reset(self, key: jax.Array, centre: Params, like: EpisodeState | None = None) -> EpisodeState:
        """A new episode with physics drawn around `centre`. `like`: an episode state whose host
        environment to reuse (host tasks; ignored by JAX tasks)."""
        kp, kr = jax.random.split(key)
        params = self.episode_params(kp, centre)
        if self.task.host:
            physics, obs = self.task.open(kr, params, None if like is None else like.physics)
        else:
            physics = self.task.reset(kr, params)
            obs = self.task.observe(physics, params)
        obs = self.noisy(jax.random.fold_in(key, _RESET_NOISE), obs, centre)
        return EpisodeState(physics, params, jnp.zeros((), jnp.int32), obs)

    def reattach(self, tree):
        """`tree` (a restored round state, say) with each host task's episode made again in this process
        (`HostTask.reattach`); the tree itself where the task is not a host task."""
        if not self.task.host:
            return tree
        again = lambda x: x.replace(physics=self.task.reattach(x.physics, x.params, x.t)) if _is_episode(x) else x
        return jax.tree.map(again, tree, is_leaf=_is_episode)

    def host_handles(self, tree) -> np.ndarray:
        """The handles of the host environments in `tree` (a round state, say: this process's shards of
        it), for `release`; none where the task is not a host task. A run's handles stay what its initial
        state gave them: an environment is reset in place, never replaced."""
        if not self.task.host:
            return np.zeros(0, np.int64)
        handles = [x.physics.handle for x in jax.tree.leaves(tree, is_leaf=_is_episode) if _is_episode(x)]
        local = lambda a: [s.data for s in a.addressable_shards] if isinstance(a, jax.Array) else [a]
        parts = [np.asarray(p, np.int64).reshape(-1) for h in handles for p in local(h)]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def release(self, handles: np.ndarray) -> None:
        """Closes the host environments `handles` (`host_handles` of a finished run's state)."""
        if self.task.host:
            self.task.pool.release(handles)

    def submit(self, state: EpisodeState, action: jax.Array) -> jax.Array | None:
        """Where the task's physics run on the host beside the program (`Task.submit`): starts those of
        `step(key, state, action, ...)` now and returns the ticket for that step's `pending`; else None."""
        if self.task.submit is None:
            return None
        return self.task.submit(state.physics, action, state.params)

    def step(
        self, key: jax.Array, state: EpisodeState, action: jax.Array, centre: Params, auto_reset: bool = True,
        reset_axis: str | None = None, pending: tuple[jax.Array, jax.Array] | None = None,
        active: jax.Array | None = None,
    ) -> tuple[EpisodeState, StepResult]:
        """Step, then auto-reset (with freshly drawn physics) when the episode terminated or hit its
        time limit. Truncation is reported apart from termination so that learners bootstrap on it.

        `auto_reset=False` (JAX tasks; evaluation, which masks everything after the episode's end) keeps
        stepping the finished episode and saves compiling a reset into the step.

        `reset_axis`: the name of the vmapped axis of clients stepping together, when the caller binds one
        (`jax.vmap(..., axis_name=...)`). Under vmap a per-client reset runs on every step for every client
        and is selected where done; for tasks with a `costly_reset` (MJX) it then runs under a conditional
        on any client of that axis being done instead, which skips most steps' resets (an episode lasts up
        to 1,000 steps). The values are the same either way.

        `pending`: (the ticket of `submit(state, action)`, a value computed after it): the physics' result
        is collected once that value is there (the same values as without).

        `active` (host tasks, with `auto_reset=False`: an evaluation's episodes): False leaves the host
        environment as it is (an episode that has ended), the state unchanged and the result zeros."""
        t = state.t + 1
        time_up = t >= self.task.max_episode_steps
        if self.task.host:
            return self._host_step(key, state, action, centre, t, time_up, None if auto_reset else active)
        collect = () if pending is None else (pending,)  # only tasks with `submit` take it
        physics, reward, terminated = self.task.step(state.physics, action, state.params, *collect)
        next_obs = self.noisy(jax.random.fold_in(key, _STEP_NOISE), self.task.observe(physics, state.params), centre)
        truncated = time_up & ~terminated
        done = terminated | truncated
        cont = EpisodeState(physics, state.params, t, next_obs)
        result = StepResult(reward, next_obs, terminated, truncated)
        if not auto_reset:
            return cont, result

        def with_reset(cont):
            fresh = self.reset(key, centre)
            return jax.tree.map(lambda f, c: jnp.where(done, f, c), fresh, cont)

        if reset_axis is None or not self.task.costly_reset:
            return with_reset(cont), result
        # psum over the axis is unbatched, so the conditional stays a conditional under the vmap
        any_done = jax.lax.psum(done.astype(jnp.int32), reset_axis) > 0
        return jax.lax.cond(any_done, with_reset, lambda c: c, cont), result

    def _host_step(self, key, state, action, centre, t, time_up, active):
        kp, kr = jax.random.split(key)
        next_params = self.episode_params(kp, centre)  # used by the host only if the episode ends
        physics, reward, next_obs, terminated, truncated, reset_obs = self.task.host_step(
            state.physics, state.t, action, time_up, kr, next_params, active
        )
        done = terminated | truncated
        next_obs = self.noisy(jax.random.fold_in(key, _STEP_NOISE), next_obs, centre)
        reset_obs = self.noisy(jax.random.fold_in(key, _RESET_NOISE), reset_obs, centre)
        new_state = EpisodeState(
            physics,
            jax.tree.map(lambda n, o: jnp.where(done, n, o), next_params, state.params),
            jnp.where(done, 0, t),
            jnp.where(done, reset_obs, next_obs),
        )
        if active is not None:
            new_state = jax.tree.map(lambda n, o: jnp.where(active, n, o), new_state, state)
        return new_state, StepResult(reward, next_obs, terminated, truncated)
