"""FedKL (Xie & Song, IEEE JSAC 2023) as a TD3 strategy: KL-penalised local actor updates.

Server: sample-weighted FedAvg of actor and critics [code]; targets reset to the averaged online
networks [ours, as QAvg]. Client: the deterministic actor is read as N(mu(s), sigma_pi^2), so that
KL(mu_a, mu_b) = ||mu_a - mu_b||^2 / (2 sigma_pi^2) [ours, for TD3], and the actor loss gains

    beta * mean KL(mu_old, mu_theta) + sigma * mean sqrt(max(KL(mu_global, mu_theta), 1e-8))

with mu_global the actor received at the round start and mu_old a snapshot refreshed every
`snapshot_interval` actor updates (and at every download) [code: refreshed per local iteration]. After each
actor update beta and sigma adapt [code]: halved when the measured KL is below target / 1.1, doubled above
target * 1.1, clamped to [1e-8, 20] (sigma never below its initial value). Both are client state carried
across rounds. The targets default to the paper's (2e-4, 7e-2), set for a PPO-scale surrogate; they are
flags because TD3's Q-scale loss may want others.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from fdrl_jax.strategies.base import (Strategy, adopt_global, average_each_network, broadcast_global_actor,
                                      first_upload, record_global)
from fdrl_jax.strategies.frl import sample_weights


@struct.dataclass
class FedKLClient:
    beta: jax.Array
    sigma: jax.Array
    global_params: dict  # mu_global: the actor received at the round start
    old_params: dict  # mu_old: the snapshot
    updates: jax.Array  # actor updates since the last snapshot


def kl(td3, params_a, params_b, masks, obs, policy_std) -> jax.Array:
    """Per-sample KL(N(mu_a, s^2) || N(mu_b, s^2)) = ||mu_a - mu_b||^2 / (2 s^2), s = policy_std * max_action."""
    mu_a, _ = td3.actor.apply({"params": params_a, "masks": masks}, obs)
    mu_b, _ = td3.actor.apply({"params": params_b, "masks": masks}, obs)
    s = policy_std * td3.max_action
    return jnp.sum((mu_a - mu_b) ** 2, axis=-1) / (2 * s**2)


def adapt(coef, measured, target, low, high=20.0):
    """Halve below target/1.1, double above target*1.1, clamp to [low, high]."""
    coef = jnp.where(measured < target / 1.1, coef / 2, jnp.where(measured > target * 1.1, coef * 2, coef))
    return jnp.clip(coef, low, high)


def _upload(client, server=None):
    return {"actor": client.agent.actor.variables, "critic": client.agent.critic.variables}


def _download(client, global_payload, server):
    """Adopt the global model; it is both the global and the old snapshot until the next refresh."""
    client = adopt_global(client, global_payload, reset_targets=True)
    g = global_payload["actor"]["params"]
    return client.replace(fed=client.fed.replace(global_params=g, old_params=g, updates=jnp.zeros((), jnp.int32)))


def make_fedkl(average: str = "mean", policy_std: float = 1.0, kl_target: float = 2e-4,
               global_target: float = 7e-2, beta: float = 1.0, sigma: float = 1.0,
               snapshot_interval: int = 10) -> Strategy:
    def init_client(agent):
        p = agent.actor.params
        return FedKLClient(jnp.asarray(beta, jnp.float32), jnp.asarray(sigma, jnp.float32), p, p,
                           jnp.zeros((), jnp.int32))

    def actor_terms(fed, td3, params, masks, batch):
        kl_old = jnp.mean(kl(td3, fed.old_params, params, masks, batch.obs, policy_std))
        kl_global = kl(td3, fed.global_params, params, masks, batch.obs, policy_std)
        penalty = fed.beta * kl_old + fed.sigma * jnp.mean(jnp.sqrt(jnp.maximum(kl_global, 1e-8)))
        return penalty, {"fedkl_penalty": penalty}

    def after_actor(fed, td3, agent, batch):
        params, masks = jax.lax.stop_gradient(agent.actor.params), agent.actor.masks
        kl_old = jnp.mean(kl(td3, fed.old_params, params, masks, batch.obs, policy_std))
        kl_global = jnp.mean(kl(td3, fed.global_params, params, masks, batch.obs, policy_std))
        updates = fed.updates + 1
        refresh = updates >= snapshot_interval
        return fed.replace(
            beta=adapt(fed.beta, kl_old, kl_target, 1e-8),
            sigma=adapt(fed.sigma, kl_global, global_target, sigma),
            old_params=jax.tree.map(lambda n, o: jnp.where(refresh, n, o), params, fed.old_params),
            updates=jnp.where(refresh, 0, updates),
        )

    return Strategy(
        name="fedkl",
        init_server=first_upload(_upload),
        upload=_upload,
        aggregate=average_each_network(average),
        download=_download,
        eval_actor=broadcast_global_actor,
        commit=record_global,
        weights=sample_weights,
        init_client=init_client,
        actor_terms=actor_terms,
        after_actor=after_actor,
        doc={
            "weights": "local sample counts [code]",
            "targets": "reset to the averaged online networks [ours]",
            "kl": "deterministic actor read as N(mu, sigma_pi^2): KL = ||dmu||^2 / (2 sigma_pi^2) [ours]",
            "policy_std": policy_std,
            "kl_target": kl_target,
            "global_target": global_target,
            "beta_init": beta,
            "sigma_init": sigma,
            "snapshot_interval": snapshot_interval,
            "snapshot": "refreshed every snapshot_interval actor updates and at each download [ours]",
            "aux_model": "local, never uploaded [ours]",
            "average": average,
        },
    )
