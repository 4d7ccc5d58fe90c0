"""QAvg (Jin et al., AISTATS 2022; deep version DDPGAvg) = FedAvg of actor and critics.

Every round the clients upload actor and both critics; the server averages them with uniform weights
1/K [code]; clients restart from the average and reset their targets to the averaged online networks
[code]. No server state beyond the last global model, no client loss term. Replay buffers and Adam
states are kept across rounds [ours]; `reset_buffers` empties the buffers after every round instead, as
Jin's code rebuilt them [code]. The auxiliary model stays local.
"""
from __future__ import annotations

import jax.numpy as jnp

from fdrl_jax.strategies.base import (Strategy, adopt_global, average_each_network, broadcast_global_actor,
                                      first_upload, record_global, uniform_weights)


def make_qavg(average: str = "mean", reset_buffers: bool = False) -> Strategy:
    def upload(client, server=None):
        return {"actor": client.agent.actor.variables, "critic": client.agent.critic.variables}

    def emptied(client):
        if not reset_buffers:
            return client
        zero = jnp.zeros((), jnp.int32)
        return client.replace(buffer=client.buffer.replace(ptr=zero, size=zero))

    return Strategy(
        name="qavg",
        init_server=first_upload(upload),
        upload=upload,
        aggregate=average_each_network(average),
        download=lambda client, global_payload, server: emptied(adopt_global(client, global_payload, True)),
        eval_actor=broadcast_global_actor,
        commit=record_global,
        weights=uniform_weights,
        doc={
            "weights": "uniform 1/K [code]",
            "targets": "reset to the averaged online networks [code]",
            "replay": "emptied after every round [code]" if reset_buffers else "kept across rounds [ours]",
            "adam": "local Adam states kept across rounds [ours]",
            "aux_model": "local, never uploaded [ours]",
            "average": average,
        },
    )
