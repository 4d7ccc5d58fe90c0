"""Evaluation of a deterministic actor on one client's environment (docs/design.md §2.4)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.dynamic import DynamicEnv, EpisodeState
from fdrl_jax.td3 import TD3

_EPISODES = "eval_episodes"  # the axis of a client's evaluation episodes, when there are several


def stops_early(env: DynamicEnv) -> bool:
    """Whether an evaluation is better off ending with its last episode (`evaluate`'s `stop_axis`) than
    scanning to the time limit: where episodes can end early and a step is a host call or an MJX solve.
    A JAX task's step costs less than reading the loop's predicate on the host, which a GPU does once
    per step of a loop whose trip count is not known (a scan's is)."""
    task = env.task
    return task.terminates and (task.host or task.host_physics or task.costly_reset)


def evaluate(td3: TD3, env: DynamicEnv, actor_variables: dict, centre, key: jax.Array, episodes: int,
             like: EpisodeState | None = None, stop_axis: str | None = None) -> jax.Array:
    """Mean undiscounted return of `episodes` full episodes (until termination or the time limit), each
    with physics freshly drawn around the client's centre. `like`: the client's evaluation environment
    (host tasks reuse its host environment instead of opening one per episode).

    `stop_axis`: the name of the vmapped axis of clients evaluated together, when the caller binds one
    and no other vmap is outside it. Their episodes then stop stepping once every one of them has ended,
    instead of at the time limit; the returns are the same."""
    # a host task's episodes on the client's one evaluation environment are played in turn: side by side
    # they would all step that one environment
    in_turn = episodes > 1 and like is not None and env.task.host
    axes = stop_axis if episodes == 1 or in_turn else (stop_axis, _EPISODES)  # what the loop's predicate spans

    def episode(k):
        k_reset, k_steps = jax.random.split(k)
        state = env.reset(k_reset, centre, like)
        step_keys = jax.random.split(k_steps, env.max_episode_steps)

        def body(carry):
            t, state, ret, alive = carry
            action, _ = td3.actor.apply(actor_variables, state.obs)
            # a host task's environment is stepped no further once its episode has ended: stepping it to the
            # time limit would be most of a Box2D run's host steps
            new_state, res = env.step(step_keys[t], state, action, centre, auto_reset=False, active=alive)
            ret = ret + jnp.where(alive, res.reward, 0.0)
            return t + 1, new_state, ret, alive & ~(res.terminated | res.truncated)

        init = (jnp.zeros((), jnp.int32), state, jnp.zeros(()), jnp.ones((), bool))
        if stop_axis is None:
            return jax.lax.fori_loop(0, env.max_episode_steps, lambda _, c: body(c), init)[2]
        # psum over the axis is unbatched, so the loop's predicate is too: a batched one would run every
        # client to the last one's end anyway (a select per step), and host callbacks refuse it
        go_on = lambda c: (jax.lax.psum(c[3].astype(jnp.int32), axes) > 0) & (c[0] < env.max_episode_steps)
        _, _, ret, _ = jax.lax.while_loop(go_on, body, init)
        return ret

    keys = jax.random.split(key, episodes)
    if episodes == 1:  # the default: a size-1 vmap would batch the whole episode (MJX's loops too) once more
        return episode(keys[0])
    if in_turn:
        return jnp.mean(jax.lax.map(episode, keys))
    return jnp.mean(jax.vmap(episode, axis_name=_EPISODES)(keys))
