"""AFedPG (Lan et al., ICLR 2025) as a TD3 strategy: asynchronous arrivals, delay-adaptive lookahead,
normalised momentum steps.

Simulated asynchrony [ours]: every round each client runs its N_c local steps; its compute time is its
own speed (drawn once, U(0.5, 1.5)) times a per-round log-normal jitter (sigma 0.3), and uploads reach
the server in the order of those times. The server applies them one arrival after another (a
`lax.scan` over arrivals), so a client's update, computed from the version k0 it downloaded, lands at
version k0 + delta (delta = its place in the arrival order):

    d <- (1 - alpha) d + alpha g,   theta_prev <- theta,   theta <- theta + eta d / ||d||,   k <- k + 1

with alpha = (k0 + 1)^(-4/5), the delayed index [paper: alpha_k ~ k^(-4/5)], and eta calibrated to the
median norm of the first round's updates (optionally decayed by `eta_decay` per round) [ours]. The client
uploads its actor change g = theta_after - theta_tilde [ours, for TD3], where theta_tilde is the lookahead
it started from, theta_tilde = theta + ((1 - alpha)/alpha)(theta - theta_prev) with alpha = (k + 1)^(-4/5).
Critics: FedAvg of the arrived clients [ours]; targets reset to the downloaded networks [ours]. The global
model that is evaluated is theta (not the lookahead).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from fdrl_jax.sparse import apply_masks
from fdrl_jax.strategies.base import Strategy, average_network, broadcast_global_actor, uniform_weights


@struct.dataclass
class AFedPGClient:
    speed: jax.Array  # the client's mean compute time per round (simulated)
    start: dict  # theta_tilde: the actor params this round's local steps started from


def alpha_at(k) -> jax.Array:
    return (jnp.asarray(k, jnp.float32) + 1.0) ** (-0.8)


def tree_norm(tree) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(x.astype(jnp.float32) ** 2) for x in jax.tree.leaves(tree)))


def server_steps(theta, theta_prev, d, k, eta, deltas, order, k0):
    """Apply the arrivals `deltas` (leading K) in `order`; returns (theta, theta_prev, d, k)."""
    alpha = alpha_at(k0)

    def arrive(carry, i):
        theta, theta_prev, d, k = carry
        g = jax.tree.map(lambda x: x[i], deltas)
        d = jax.tree.map(lambda dd, gg: (1 - alpha) * dd + alpha * gg, d, g)
        scale = eta / jnp.maximum(tree_norm(d), 1e-12)
        new = jax.tree.map(lambda t, dd: t + scale * dd, theta, d)
        return (new, theta, d, k + 1), None

    (theta, theta_prev, d, k), _ = jax.lax.scan(arrive, (theta, theta_prev, d, k), order)
    return theta, theta_prev, d, k


def _init_client(agent):
    return AFedPGClient(jnp.ones(()), agent.actor.params)


def _commit(server, global_payload, payloads):
    masks = global_payload["actor"]["masks"]  # after ST's pruning: keep the server's vectors on them
    return {**server, "global": global_payload, "theta_prev": apply_masks(server["theta_prev"], masks),
            "d": apply_masks(server["d"], masks)}, global_payload


def _download(client, global_payload, server):
    """Start from the lookahead theta + ((1 - alpha)/alpha)(theta - theta_prev); critics and targets adopted."""
    theta, masks = global_payload["actor"]["params"], global_payload["actor"]["masks"]
    alpha = alpha_at(server["k"])
    look = apply_masks(jax.tree.map(lambda t, p: t + (1 - alpha) / alpha * (t - p), theta, server["theta_prev"]),
                       masks)
    agent = client.agent
    actor = agent.actor.replace(variables={"params": look, "masks": masks})
    critic = agent.critic.replace(variables=global_payload["critic"])
    agent = agent.replace(actor=actor, critic=critic, actor_target=look,
                          critic_target=global_payload["critic"]["params"])
    return client.replace(agent=agent, fed=client.fed.replace(start=look))


def _with_speeds(clients):
    """Each client's mean compute time per round, drawn once: U(0.5, 1.5)."""
    k = uniform_weights(clients).shape[0]
    speeds = jax.random.uniform(jax.random.fold_in(clients.key[0], 0xA5), (k,), minval=0.5, maxval=1.5)
    return clients.replace(fed=clients.fed.replace(speed=speeds))


def make_afedpg(average: str = "mean", eta: float = 0.0, eta_decay: float = 1.0, jitter: float = 0.3) -> Strategy:
    """`eta` 0 = calibrate to the median first-round update norm."""

    def upload(client, server=None):
        agent = client.agent
        delta = jax.tree.map(jnp.subtract, agent.actor.params, client.fed.start)
        noise = jax.random.normal(jax.random.fold_in(client.key, 0x5EED), ())
        return {
            "actor": {"params": delta, "masks": agent.actor.masks},  # the actor's change g, not its weights
            "critic": agent.critic.variables,
            "compute_time": client.fed.speed * jnp.exp(jitter * noise),
        }

    def init_server(clients):
        actor = jax.tree.map(lambda x: x[0], clients.agent.actor.variables)
        critic = jax.tree.map(lambda x: x[0], clients.agent.critic.variables)
        zeros = jax.tree.map(jnp.zeros_like, actor["params"])
        return {"global": {"actor": actor, "critic": critic}, "theta_prev": actor["params"], "d": zeros,
                "k": jnp.zeros((), jnp.int32), "eta": jnp.asarray(eta, jnp.float32), "rounds": jnp.zeros((), jnp.int32)}

    def aggregate(server, payloads, weights):
        deltas = payloads["actor"]["params"]
        norms = jax.vmap(tree_norm)(deltas)
        eta_now = jnp.where(server["eta"] > 0, server["eta"], jnp.median(norms))
        order = jnp.argsort(payloads["compute_time"])
        theta = server["global"]["actor"]["params"]
        theta, theta_prev, d, k = server_steps(theta, server["theta_prev"], server["d"], server["k"],
                                               eta_now * eta_decay ** server["rounds"].astype(jnp.float32),
                                               deltas, order, server["k"])
        masks = jax.tree.map(lambda m: jnp.any(m, axis=0), payloads["actor"]["masks"])
        actor = {"params": theta, "masks": masks}
        server = {**server, "theta_prev": theta_prev, "d": d, "k": k, "eta": eta_now, "rounds": server["rounds"] + 1}
        return server, {"actor": actor, "critic": average_network(payloads["critic"], weights, average)}

    return Strategy(
        name="afedpg",
        init_server=init_server,
        upload=upload,
        aggregate=aggregate,
        download=_download,
        eval_actor=broadcast_global_actor,
        commit=_commit,
        weights=uniform_weights,
        init_client=_init_client,
        init_clients=_with_speeds,
        doc={
            "asynchrony": "simulated: per-client speed U(0.5, 1.5) x log-normal jitter per round; arrivals in time order [ours]",
            "alpha": "(k0 + 1)^(-4/5) with k0 the version the client started from (delayed index)",
            "eta": "median first-round update norm [ours]" if eta == 0 else eta,
            "eta_decay": eta_decay,
            "client_update": "actor change from the lookahead point [ours, for TD3]",
            "critics": "FedAvg of the arrived clients [ours]",
            "targets": "reset to the downloaded networks [ours]",
            "aux_model": "local, never uploaded [ours]",
            "average": average,
        },
    )
