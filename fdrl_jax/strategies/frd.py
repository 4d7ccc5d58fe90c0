"""FRD (cited by the paper as Jiang et al. 2025; closest public method FedHPD, AAMAS 2025) as a TD3
strategy: federated policy distillation on a public state set, no weights shared.

A public state set S_pub (`public_states` states visited by a uniform-random policy in the nominal
environment, from a fixed key) is fixed at the start [ours]. Every round each client sends its actions
mu_k(S_pub); the server averages them, a(s) = mean_k mu_k(s); each client then takes `distill_steps` Adam
steps on its actor with `coef * mean ||mu_theta(s) - a(s)||^2` over minibatches of S_pub (the KL between
Gaussians N(mu, sigma^2) with one fixed sigma reduces to this). Critics, targets and masks stay local:
under ST nothing is averaged, so nothing is pruned. There is no global model: each client's own actor is
evaluated on its own environment and the reported return is the mean over clients [ours].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.dynamic import DynamicEnv
from fdrl_jax.strategies.base import Strategy, uniform_weights
from fdrl_jax.td3 import adam_step, make_td3_for


def sample_public_states(env: DynamicEnv, key: jax.Array, n: int) -> jax.Array:
    """n states visited by a uniform-random policy in the nominal environment (auto-reset)."""
    nominal = DynamicEnv(env.task, spread=0.0, fluctuation=0.0)  # clean: no noise, nominal physics
    centre = nominal.sample_centre(key)
    k_reset, k_steps = jax.random.split(key)

    def body(state, k):
        k_a, k_e = jax.random.split(k)
        a = jax.random.uniform(k_a, (env.act_dim,), minval=-env.max_action, maxval=env.max_action)
        state, _ = nominal.step(k_e, state, a, centre)
        return state, state.obs

    _, states = jax.lax.scan(body, nominal.reset(k_reset, centre), jax.random.split(k_steps, n))
    if env.obs_dim != nominal.obs_dim:  # "append" noise mode: the clients' inputs are wider
        states = jnp.pad(states, ((0, 0), (0, env.obs_dim - nominal.obs_dim)))
    return states


def make_frd(config, env: DynamicEnv, average: str = "mean", public_states: int = 5000, distill_steps: int = 10,
             distill_batch: int = 256, coef: float = 1.0, seed: int = 12345) -> Strategy:
    del average  # nothing is averaged but actions
    td3 = make_td3_for(config, env)

    def init_server(clients):
        return {"public_states": sample_public_states(env, jax.random.key(seed), public_states)}

    def upload(client, server):
        actions, _ = td3.actor.apply(client.agent.actor.variables, server["public_states"])
        return {"actions": actions}

    def aggregate(server, payloads, weights):
        w = weights / jnp.sum(weights)
        return server, {"actions": jnp.tensordot(w, payloads["actions"], axes=1)}

    def distill_actions(client, global_payload, server):
        states, target = server["public_states"], global_payload["actions"]
        key, k_steps = jax.random.split(client.key)

        def distill(actor, k):
            idx = jax.random.randint(k, (distill_batch,), 0, states.shape[0])

            def loss(params):
                mu, _ = td3.actor.apply({"params": params, "masks": actor.masks}, states[idx])
                return coef * jnp.mean(jnp.sum((mu - target[idx]) ** 2, axis=-1))

            return adam_step(td3.actor_opt, actor, jax.grad(loss)(actor.params)), None

        actor, _ = jax.lax.scan(distill, client.agent.actor, jax.random.split(k_steps, distill_steps))
        return client.replace(agent=client.agent.replace(actor=actor), key=key)

    return Strategy(
        name="frd",
        init_server=init_server,
        upload=upload,
        aggregate=aggregate,
        download=lambda client, global_payload, server: client,  # nothing to adopt: no weights are sent
        after_download=distill_actions,
        eval_actor=lambda server, clients: clients.agent.actor.variables,
        weights=uniform_weights,
        doc={
            "shared": "actions on the public states only; no weights [code: FedHPD]",
            "public_states": f"{public_states} states of a uniform-random policy in the nominal environment [ours]",
            "distill": f"{distill_steps} Adam steps (actor lr) of {coef} * mean ||mu - a||^2, minibatch {distill_batch}",
            "evaluation": "each client's own actor on its own environment; mean over clients [ours]",
            "st": "masks stay local; nothing averaged, nothing pruned",
            "aux_model": "local, never uploaded [ours]",
        },
    )
