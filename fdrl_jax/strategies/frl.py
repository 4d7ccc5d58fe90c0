"""FRL (cited by the paper as Chen 2024) as a TD3 strategy.

The citation could not be pinned to one paper, so this mapping is ours [ours]: synchronous FedAvg of the
actor, both critics **and their targets**, weighted by each client's number of local samples
(theta = sum_k n_k theta_k / sum_k n_k). It differs from QAvg in the sample weighting and in averaging
the targets instead of resetting them to the averaged online networks.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from fdrl_jax.strategies.base import (Strategy, adopt_global, average_each_network, broadcast_global_actor,
                                      first_upload, record_global, uniform_weights)


def sample_weights(clients) -> jax.Array:
    """n_k / sum n_k with n_k the client's number of stored samples (all equal when clients step in lockstep)."""
    n = clients.buffer.size.astype(jnp.float32)
    return jnp.where(jnp.sum(n) > 0, n / jnp.maximum(jnp.sum(n), 1.0), uniform_weights(clients))


def make_frl(average: str = "mean") -> Strategy:
    def upload(client, server=None):
        agent = client.agent
        # targets travel as networks gated by the online masks, so ST and the sparse count treat them alike
        return {
            "actor": agent.actor.variables,
            "critic": agent.critic.variables,
            "actor_target": {"params": agent.actor_target, "masks": agent.actor.masks},
            "critic_target": {"params": agent.critic_target, "masks": agent.critic.masks},
        }

    return Strategy(
        name="frl",
        init_server=first_upload(upload),
        upload=upload,
        aggregate=average_each_network(average),  # all four entries are networks (targets gated by the online masks)
        download=lambda client, global_payload, server: adopt_global(client, global_payload, reset_targets=False),
        eval_actor=broadcast_global_actor,
        commit=record_global,
        weights=sample_weights,
        doc={
            "mapping": "ours: the citation (Chen 2024) could not be pinned to one paper",
            "weights": "local sample counts n_k / sum n_k [ours]",
            "targets": "averaged like the online networks (not reset) [ours]",
            "replay": "kept across rounds [ours]",
            "adam": "local Adam states kept across rounds [ours]",
            "aux_model": "local, never uploaded [ours]",
            "average": average,
        },
    )

