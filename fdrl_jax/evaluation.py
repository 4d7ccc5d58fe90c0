"""Evaluation of a deterministic actor on one client's environment (docs/design.md §2.4)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.dynamic import DynamicEnv, EpisodeState
from fdrl_jax.td3 import TD3


def evaluate(td3: TD3, env: DynamicEnv, actor_variables: dict, centre, key: jax.Array, episodes: int,
             like: EpisodeState | None = None) -> jax.Array:
    """Mean undiscounted return of `episodes` full episodes (until termination or the time limit), each
    with physics freshly drawn around the client's centre. `like`: the client's evaluation environment
    (host tasks reuse its host environment instead of opening one per episode)."""

    def episode(k):
        k_reset, k_steps = jax.random.split(k)
        state = env.reset(k_reset, centre, like)

        def body(carry, k_step):
            state, ret, alive = carry
            action, _ = td3.actor.apply(actor_variables, state.obs)
            # a host task's environment is stepped no further once its episode has ended: stepping it to the
            # time limit would be most of a Box2D run's host steps
            new_state, res = env.step(k_step, state, action, centre, auto_reset=False, active=alive)
            ret = ret + jnp.where(alive, res.reward, 0.0)
            alive = alive & ~(res.terminated | res.truncated)
            return (new_state, ret, alive), None

        init = (state, jnp.zeros(()), jnp.ones((), bool))
        (_, ret, _), _ = jax.lax.scan(body, init, jax.random.split(k_steps, env.max_episode_steps))
        return ret

    keys = jax.random.split(key, episodes)
    if episodes == 1:  # the default: a size-1 vmap would batch the whole episode (MJX's loops too) once more
        return episode(keys[0])
    return jnp.mean(jax.vmap(episode)(keys))
