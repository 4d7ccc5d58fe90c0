"""The strategy interface: a federated method as a small set of pure functions.

Per-client functions (`init_client`, `actor_terms`, `upload`, `download`) are written for one client and
vmapped over the clients axis by the round; `aggregate` sees payloads stacked on that axis (leading K)
and is written as reductions over it, so the axis can later be sharded across devices.

A *payload* is a dict; entries that are Flax variables `{"params", "masks"}` are sparse networks (ST
prunes them after aggregation and communication counts them in a sparse encoding).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import traverse_util

Tree = Any


class Strategy(NamedTuple):
    """A federated method.

    init_server(clients) -> server state, from the initial clients (leading K axis).
    init_client(agent) -> per-client strategy state (e.g. FedKL's beta/sigma), from the client's initial agent.
    init_clients(clients) -> clients: a run-level pass over the initial clients (leading K), e.g. AFedPG's speeds.
    actor_terms(fed, td3, actor_params, actor_masks, batch) -> (extra actor loss, info), or None.
    after_actor(fed, td3, agent, batch) -> fed: per-client state update after each actor step, or None.
    upload(client, server) -> payload of one client (the server state as last broadcast, e.g. FRD's public states).
    aggregate(server, payloads (K, ...), weights (K,)) -> (server, global payload).
    prune(global payload, payloads) -> global payload: ST's top-k pruning of the aggregate back to the clients'
        budgets, between aggregate and commit (`round.aggregate_and_prune`), or None.
    commit(server, global payload, payloads) -> (server, global payload): the server's last step, after ST's
        pruning: records the global model (SCCD also distils its head there, within the pruned masks).
    download(client, global payload, server) -> client: adopt what was sent (ST re-syncs masks after it).
    after_download(client, global payload, server) -> client: local steps on what was adopted (FRD's and
        SCCD's distillation), or None.
    eval_actor(server, clients) -> actor variables with leading K: what each client's env evaluates.
    weights(clients) -> (K,) aggregation weights.
    """

    name: str
    init_server: Callable[[Any], Any]
    upload: Callable[[Any, Any], dict]
    aggregate: Callable[[Any, dict, jax.Array], tuple[Any, dict]]
    download: Callable[[Any, dict, Any], Any]
    eval_actor: Callable[[Any, Any], dict]
    weights: Callable[[Any], jax.Array]
    commit: Callable[[Any, dict, dict], tuple[Any, dict]] = lambda server, global_payload, payloads: (
        server, global_payload)
    prune: Callable[[dict, dict], dict] | None = None
    after_download: Callable | None = None
    init_client: Callable[[Any], Any] = lambda agent: None
    init_clients: Callable[[Any], Any] = lambda clients: clients
    actor_terms: Callable | None = None
    after_actor: Callable | None = None
    doc: dict = {}


def is_network(entry: Any) -> bool:
    return isinstance(entry, dict) and set(entry) == {"params", "masks"}


def uniform_weights(clients: Any) -> jax.Array:
    k = jax.tree.leaves(clients)[0].shape[0]
    return jnp.full((k,), 1.0 / k)


def average_network(variables: dict, weights: jax.Array, mode: str = "mean") -> dict:
    """Weighted average of stacked network variables (leading K).

    mode "mean": sum_k w_k theta_k with zeros included (the paper's plain mean);
    "holders": per entry, the weighted mean over the clients whose mask holds it.
    The aggregate's mask is the union of the clients' masks (ST prunes it back to the budgets)."""
    w = weights / jnp.sum(weights)
    bcast = lambda x: w.reshape((-1,) + (1,) * (x.ndim - 1)).astype(x.dtype)
    masks = jax.tree.map(lambda m: jnp.any(m, axis=0), variables["masks"])
    summed = jax.tree.map(lambda p: jnp.sum(bcast(p) * p, axis=0), variables["params"])
    if mode == "holders":
        flat_sum, flat_masks = traverse_util.flatten_dict(summed), traverse_util.flatten_dict(variables["masks"])
        for path, m in flat_masks.items():
            mf = m.astype(flat_sum[path].dtype)
            held = jnp.sum(bcast(mf) * mf, axis=0)
            flat_sum[path] = jnp.where(held > 0, flat_sum[path] / jnp.where(held > 0, held, 1.0), 0.0)
        summed = traverse_util.unflatten_dict(flat_sum)
    elif mode != "mean":
        raise ValueError(f"average: got {mode!r}; allowed: mean, holders")
    return {"params": summed, "masks": masks}


def first_upload(upload: Callable) -> Callable:
    """`init_server` of the methods with one global model: client 0's upload. The clients share their
    initial weights (each has its own masks), so client 0's networks stand for the global model until
    the first aggregate replaces it."""
    return lambda clients: {"global": jax.tree.map(lambda x: x[0], jax.vmap(upload)(clients))}


def average_each_network(average: str = "mean") -> Callable:
    """`aggregate` of the methods whose payload is networks only, each averaged (`average_network`),
    and whose server keeps nothing but the last global model (see `record_global`)."""
    def aggregate(server: Any, payloads: dict, weights: jax.Array) -> tuple[Any, dict]:
        return server, {name: average_network(v, weights, average) for name, v in payloads.items()}

    return aggregate


def record_global(server: Any, global_payload: dict, payloads: dict) -> tuple[Any, dict]:
    """`commit` of the methods whose server keeps only the last global model."""
    return {"global": global_payload}, global_payload


def broadcast_global_actor(server: Any, clients: Any) -> dict:
    """`eval_actor` of the methods with one global model: the server's actor, for every client."""
    k = uniform_weights(clients).shape[0]
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (k,) + x.shape), server["global"]["actor"])


def adopt_global(client: Any, global_payload: dict, reset_targets: bool) -> Any:
    """The client restarts from the global actor and critics; its targets are reset to them
    (`reset_targets`) or taken from the payload's averaged targets."""
    agent = client.agent
    actor = agent.actor.replace(variables=global_payload["actor"])
    critic = agent.critic.replace(variables=global_payload["critic"])
    if reset_targets:
        targets = global_payload["actor"]["params"], global_payload["critic"]["params"]
    else:
        targets = global_payload["actor_target"]["params"], global_payload["critic_target"]["params"]
    agent = agent.replace(actor=actor, critic=critic, actor_target=targets[0], critic_target=targets[1])
    return client.replace(agent=agent)
