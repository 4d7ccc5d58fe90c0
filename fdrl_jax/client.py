"""A client's local phase: act, step its environment, store, and learn, one update per env step (under
`td3.update_order` sample-first the update comes before the store, beside host physics).

`make_client_update` returns pure functions for ONE client; the round vmaps them over the clients axis.
The global step index `t` is shared by all clients and passed unbatched, so the schedule (warm-up,
delayed actor updates, drop/grow) stays a real `lax.cond` under vmap instead of computing both branches.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.dynamic import DynamicEnv, EpisodeState
from fdrl_jax import sparse
from fdrl_jax.auxiliary import update_aux
from fdrl_jax.config import Config, buffer_capacity, local_steps
from fdrl_jax.diagnostics import MAX_REDUCED, mask_changed
from fdrl_jax.evaluation import evaluate
from fdrl_jax.replay import Batch, ReplayBuffer, replay_add, replay_init, replay_sample
from fdrl_jax.strategies.base import Strategy
from fdrl_jax.td3 import (NETWORKS, TD3, AgentState, SparseNet, adopt_masks, init_agent, make_td3_for, update_actor,
                          update_critic, update_targets)


@struct.dataclass
class ClientState:
    agent: AgentState
    buffer: ReplayBuffer
    env: EpisodeState
    eval_env: EpisodeState  # the environment the global model is evaluated on (its own, not the training one)
    centre: Any  # the client's physical-parameter centre scales
    fed: Any  # the strategy's per-client state
    key: jax.Array
    episode_return: jax.Array  # running return of the current training episode


# Per-step training metrics; each is averaged over the steps where its flag (`_flag`: its name + "_n", or
# the one it shares) is 1, or for those in `diagnostics.MAX_REDUCED`, their maximum over those steps.
METRIC_NAMES = ("critic_loss", "q", "actor_loss", "aux_l1", "aux_l2", "aux_j1", "aux_j2", "episode_return",
                "actor_step_norm", "aux_step_norm", "q_abs_max")
# the diagnostics recorded on exactly the steps of another metric share its flag: fewer per-step buffers
SHARED_FLAGS = {"actor_step_norm": "actor_loss", "aux_step_norm": "aux_l1", "q_abs_max": "q"}
AM_METRICS = ("aux_l1", "aux_l2", "aux_j1", "aux_j2", "aux_step_norm")


def metric_names(config: Config) -> tuple[str, ...]:
    """The metrics that `config`'s steps record: AM's only under AM (every one is a buffer written at
    every step of the local phase)."""
    return tuple(n for n in METRIC_NAMES if config.am or n not in AM_METRICS)


def _flag(name: str) -> str:
    return SHARED_FLAGS.get(name, name) + "_n"


class ClientFns(NamedTuple):
    td3: TD3
    init: Callable[..., ClientState]
    # both also take `reset_axis=`: the name of a vmapped clients axis bound by the caller (DynamicEnv.step)
    step: Callable[[ClientState, jax.Array], tuple[ClientState, dict]]
    local_phase: Callable[[ClientState, jax.Array], tuple[ClientState, dict]]
    # evaluate(actor variables, centre, key, eval_env, stop_axis=None) -> the return of `env.eval_episodes`
    # episodes of `actor` on the client's own evaluation environment (`fdrl_jax.evaluation.evaluate`)
    evaluate: Callable[..., jax.Array]


def _zeros_metrics(names: tuple[str, ...] = METRIC_NAMES) -> dict:
    return {name: jnp.zeros(()) for name in dict.fromkeys([*names, *map(_flag, names)])}


def _record(metrics: dict, values: dict) -> dict:
    """`metrics` with those of `values` that it holds recorded (their flags set)."""
    metrics = dict(metrics)
    for name, v in values.items():
        if name in METRIC_NAMES and name in metrics:
            metrics[name] = jnp.asarray(v, jnp.float32)
            metrics[_flag(name)] = jnp.ones(())
    return metrics


def _accumulate(totals: dict, metrics: dict, names: tuple[str, ...]) -> dict:
    """`totals` (`_zeros_metrics`' keys) with one step's `metrics` added where their flags are set: a
    running sum, or maximum for `MAX_REDUCED`, and each flag's count of steps. A running total in the
    loop's carry instead of a buffer of every step's value: no per-step write of each metric to memory."""
    totals = dict(totals)
    for name in names:
        flag, v = metrics[_flag(name)], metrics[name]
        if name in MAX_REDUCED:
            totals[name] = jnp.maximum(totals[name], jnp.where(flag > 0, v, 0.0))
        else:
            totals[name] = totals[name] + jnp.where(flag > 0, v, 0.0)
    for f in dict.fromkeys(map(_flag, names)):
        totals[f] = totals[f] + metrics[f]
    return totals


def _finish(totals: dict, names: tuple[str, ...]) -> dict:
    """Each metric over the steps that recorded it (`_accumulate`'s totals): the mean, or the maximum
    (at least 0) for `MAX_REDUCED`; with its count of steps (name + "_n")."""
    out = {}
    for name in names:
        n = totals[_flag(name)]
        out[name] = totals[name] if name in MAX_REDUCED else totals[name] / jnp.maximum(n, 1.0)
        out[name + "_n"] = n
    return out


def _reduce_steps(per_step: dict, names: tuple[str, ...] = METRIC_NAMES) -> dict:
    """`_finish` of every step of `per_step` (arrays over steps) accumulated in order."""
    totals, _ = jax.lax.scan(lambda acc, m: (_accumulate(acc, m, names), None), _zeros_metrics(names), per_step)
    return _finish(totals, names)


def _masks_changed(start: AgentState, end: AgentState) -> dict:
    """`mask_changed/<network>` of each sparse network over one local phase."""
    return {f"mask_changed/{n}": mask_changed(getattr(start, n).masks, getattr(end, n).masks)
            for n in NETWORKS if getattr(end, n) is not None}


def drop_grow_agent(agent: AgentState, key: jax.Array, fraction: jax.Array) -> AgentState:
    """Drop/grow every sparse network of the agent (one select for all of them); Adam moments reset at
    the changed positions; targets gated by the new masks."""
    keys = dict(zip(NETWORKS, jax.random.split(key, len(NETWORKS))))
    present = [name for name in NETWORKS if getattr(agent, name) is not None]
    done = sparse.drop_grow_many([keys[n] for n in present], [getattr(agent, n).params for n in present],
                                 [getattr(agent, n).masks for n in present], fraction)
    nets = {n: SparseNet({"params": params, "masks": masks}, getattr(agent, n).opt_state)
            for n, (params, masks, _) in zip(present, done)}
    keep = {n: jax.tree.map(jnp.logical_not, changed) for n, (_, _, changed) in zip(present, done)}
    return adopt_masks(agent, nets, keep)


def make_client_update(config: Config, env: DynamicEnv, strategy: Strategy) -> ClientFns:
    td3 = make_td3_for(config, env)
    n_local = local_steps(config)
    s_cfg = config.sparse
    topology_on = config.st and s_cfg.sparsity > 0 and s_cfg.drop_fraction > 0
    names = metric_names(config)
    env_and_learn = _make_env_and_learn(config, env, td3, _make_learn(config, strategy, td3))
    next_topology_step, topology = _make_topology(config)
    segments = _make_segments(n_local, env_and_learn, next_topology_step, topology, names)

    def step(client: ClientState, t: jax.Array, reset_axis: str | None = None) -> tuple[ClientState, dict]:
        """One env step, (after warm-up) one gradient update, and drop/grow where it is due. `t`: global
        env-step index (unbatched). `local_phase` runs the same steps, with drop/grow between segments.
        `reset_axis`: see `DynamicEnv.step`."""
        client, metrics, k_learn = env_and_learn(client, t, reset_axis)
        if topology_on:
            client = jax.lax.cond(next_topology_step(t) == t, lambda c: topology(c, t, k_learn), lambda c: c, client)
        return client, metrics

    def local_phase(client: ClientState, t0: jax.Array, reset_axis: str | None = None
                    ) -> tuple[ClientState, dict]:
        """N_c local steps from global step t0 (a `lax.scan`, or `segments` with drop/grow); metrics
        averaged over the steps. `reset_axis`: see `DynamicEnv.step`."""
        if topology_on:
            start = client.agent
            client, totals = segments(client, t0, reset_axis)
            changed = _masks_changed(start, client.agent)
        else:
            def one(carry, t):
                client, metrics = step(carry[0], t, reset_axis)
                return (client, _accumulate(carry[1], metrics, names)), None

            (client, totals), _ = jax.lax.scan(one, (client, _zeros_metrics(names)), t0 + jnp.arange(n_local))
            changed = {}
        return client, {**_finish(totals, names), **changed}

    def evaluate_actor(actor: dict, centre: Any, key: jax.Array, like: EpisodeState,
                       stop_axis: str | None = None) -> jax.Array:
        return evaluate(td3, env, actor, centre, key, config.env.eval_episodes, like, stop_axis)

    return ClientFns(td3, _make_init(config, env, strategy, td3), step, local_phase, evaluate_actor)


def _make_init(config: Config, env: DynamicEnv, strategy: Strategy, td3: TD3) -> Callable[..., ClientState]:
    capacity, t_cfg = buffer_capacity(config), config.td3

    def init(weight_key: jax.Array, client_key: jax.Array, centre_key: jax.Array, obs_noise=None) -> ClientState:
        """`obs_noise`: this run's psi, for an env with `noise_leaf` (else the env's constant is used)."""
        k_mask, k_env, k_state = jax.random.split(client_key, 3)
        k_eval = jax.random.fold_in(k_env, 1)
        centre = env.sample_centre(centre_key)
        if obs_noise is not None and env.noise_leaf:
            centre = {**centre, "obs_noise": jnp.asarray(obs_noise, centre["obs_noise"].dtype)}
        agent = init_agent(td3, weight_key, k_mask)
        env_state = env.reset(k_env, centre)
        return ClientState(
            agent=agent,
            buffer=replay_init(capacity, env.obs_dim, env.act_dim, jnp.dtype(t_cfg.buffer_dtype)),
            env=env_state,
            # host tasks evaluate on an environment of their own; JAX tasks only need its structure here
            eval_env=env.reset(k_eval, centre) if env.task.host else env_state,
            centre=centre,
            fed=strategy.init_client(agent),
            key=k_state,
            episode_return=jnp.zeros(()),
        )

    return init


def _make_learn(config: Config, strategy: Strategy, td3: TD3) -> Callable:
    """One gradient update of the critics, and every `policy_delay`-th one of the actor (with AM's step
    and the strategy's hooks) and the targets."""
    t_cfg = config.td3

    def learn(agent: AgentState, buffer: ReplayBuffer, fed, key, u, metrics, ticket=None):
        """`ticket`: ones from a host step started ahead (`DynamicEnv.submit`); the batch is multiplied by
        it, so that the update runs after that start, beside the physics."""
        k_b, k_aux_b, k_c, k_aux, _ = jax.random.split(key, 5)  # the fifth is drop/grow's (topology)
        batch = replay_sample(buffer, k_b, t_cfg.batch_size)
        if ticket is not None:
            batch = batch.replace(obs=batch.obs * ticket)
        agent, info = update_critic(td3, agent, batch, k_c)
        metrics = _record(metrics, info)

        def actor_phase(operand):
            agent, fed, metrics = operand
            extra = None
            if strategy.actor_terms is not None:
                extra = lambda p: strategy.actor_terms(fed, td3, p, agent.actor.masks, batch)
            agent, info = update_actor(td3, agent, batch, extra)
            if config.am:
                aux_batch = replay_sample(buffer, k_aux_b, t_cfg.batch_size)
                agent, aux_info = update_aux(td3, agent, batch, aux_batch, k_aux)
                info = {**info, **aux_info}
            if strategy.after_actor is not None:  # e.g. FedKL's snapshot and beta/sigma adaptation
                fed = strategy.after_actor(fed, td3, agent, batch)
            return update_targets(td3, agent), fed, _record(metrics, info)

        return jax.lax.cond((u + 1) % t_cfg.policy_delay == 0, actor_phase, lambda o: o, (agent, fed, metrics))

    return learn


def _make_topology(config: Config) -> tuple[Callable, Callable]:
    """(the next step that drop/grow follows, drop/grow of a client after that step)."""
    s_cfg, warmup, interval = config.sparse, config.td3.warmup_steps, config.sparse.topology_interval
    total_steps = config.rounds * local_steps(config)

    def next_topology_step(t):
        """The first global step at or after t that drop/grow follows (every topology_interval-th update)."""
        u = jnp.maximum(t - warmup, 0)
        return warmup + u + (interval - 1 - u % interval)

    def topology(client: ClientState, t, k_learn) -> ClientState:
        """Drop/grow after the update of step t, with that step's learning key (its fifth split)."""
        k_dg = jax.random.split(k_learn, 5)[4]
        fraction = sparse.drop_fraction_at(s_cfg.drop_fraction, s_cfg.drop_schedule, t - warmup, total_steps - warmup)
        return client.replace(agent=drop_grow_agent(client.agent, k_dg, fraction))

    return next_topology_step, topology


def _make_env_and_learn(config: Config, env: DynamicEnv, td3: TD3, learn: Callable) -> Callable:
    t_cfg, warmup, max_a, names = config.td3, config.td3.warmup_steps, env.max_action, metric_names(config)
    sample_first = t_cfg.update_order == "sample-first"

    def act(client: ClientState, t, k_noise, k_rand) -> jax.Array:
        a_pi, _ = td3.actor.apply(client.agent.actor.variables, client.env.obs)
        explore = jnp.clip(a_pi + t_cfg.exploration_noise * max_a * jax.random.normal(k_noise, a_pi.shape), -max_a, max_a)
        random = jax.random.uniform(k_rand, a_pi.shape, minval=-max_a, maxval=max_a)
        return jnp.where(t < warmup, random, explore)

    def learned(client: ClientState, buffer: ReplayBuffer, t, k_learn, metrics, ticket=None):
        return jax.lax.cond(
            t >= warmup,
            lambda op: learn(op[0], buffer, op[1], k_learn, t - warmup, op[2], ticket),
            lambda op: op,
            (client.agent, client.fed, metrics),
        )

    def env_and_learn(client: ClientState, t: jax.Array, reset_axis: str | None
                      ) -> tuple[ClientState, dict, jax.Array]:
        """A step without drop/grow; also returns the step's learning key, which drop/grow draws from.
        Sample-first: the update learns from the buffer before this step's transition, while the host
        steps the physics where it can (`DynamicEnv.submit`)."""
        key, k_noise, k_rand, k_env, k_learn = jax.random.split(client.key, 5)
        action = act(client, t, k_noise, k_rand)
        metrics = _zeros_metrics(names)
        if sample_first:
            ticket = env.submit(client.env, action)
            agent, fed, metrics = learned(client, client.buffer, t, k_learn, metrics, ticket)
            pending = None if ticket is None else (ticket, metrics["critic_loss"])
            env_state, res = env.step(k_env, client.env, action, client.centre, reset_axis=reset_axis, pending=pending)
        else:
            env_state, res = env.step(k_env, client.env, action, client.centre, reset_axis=reset_axis)
        transition = Batch(client.env.obs, action, res.reward, res.next_obs, res.terminated.astype(jnp.float32))
        buffer = replay_add(client.buffer, transition)
        ep_return = client.episode_return + res.reward
        done = res.terminated | res.truncated
        metrics = jax.tree.map(lambda old, new: jnp.where(done, new, old), metrics,
                               _record(metrics, {"episode_return": ep_return}))
        if not sample_first:
            agent, fed, metrics = learned(client, buffer, t, k_learn, metrics)
        client = client.replace(agent=agent, fed=fed, buffer=buffer, env=env_state, key=key,
                                episode_return=jnp.where(done, 0.0, ep_return))
        return client, metrics, k_learn

    return env_and_learn


def _make_segments(n_local: int, env_and_learn: Callable, next_topology_step: Callable,
                   topology: Callable, names: tuple[str, ...]) -> Callable:
    def segments(client: ClientState, t0: jax.Array, reset_axis: str | None) -> tuple[ClientState, dict]:
        """The steps t0 .. t0 + N_c - 1 as `step` runs them, in segments that each end at a drop/grow step
        (or the phase's end), with drop/grow's conditional between segments instead of in every step.
        Inside a step's loop XLA copied every mask twice per step (the conditional's pass-through branch
        and its output into the loop's carry); between segments that happens once per segment."""
        t_end = t0 + n_local

        def one_step(carry):
            client, t, totals, _ = carry
            client, metrics, k_learn = env_and_learn(client, t, reset_axis)
            return client, t + 1, _accumulate(totals, metrics, names), k_learn

        def segment(carry):
            due = next_topology_step(carry[1])
            stop = jnp.minimum(due + 1, t_end)
            client, t, totals, k_learn = jax.lax.while_loop(lambda c: c[1] < stop, one_step, carry)
            client = jax.lax.cond(t - 1 == due, lambda c: topology(c, due, k_learn), lambda c: c, client)
            return client, t, totals, k_learn

        carry = (client, jnp.asarray(t0, jnp.int32), _zeros_metrics(names), client.key)
        client, _, totals, _ = jax.lax.while_loop(lambda c: c[1] < t_end, segment, carry)
        return client, totals

    return segments
