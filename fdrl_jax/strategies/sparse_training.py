"""The ST switch on the server side: wraps any strategy so that every sparse network of the aggregate
is pruned back to the clients' layer budgets by top-k magnitude, and clients that adopt a new mask
have their Adam moments reset where the mask changed (docs/design.md §2.3)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from fdrl_jax import sparse
from fdrl_jax.strategies.base import Strategy, is_network
from fdrl_jax.td3 import NETWORKS, AgentState, adopt_masks


def budgets_from(masks_stacked) -> dict:
    """Per-layer budgets k_l: the clients' (equal) active counts, rounded mean over the clients axis."""
    counts = sparse.layer_counts(masks_stacked)
    return jax.tree.map(lambda c: jnp.round(jnp.mean(c.astype(jnp.float32), axis=0)).astype(jnp.int32), counts)


def prune_payload(payload: dict, budget_source: dict, mode: str) -> dict:
    """Every network of `payload` with a budget pruned to it, all of them in one select."""
    names = [n for n, e in payload.items() if is_network(e) and n in budget_source]
    pruned = sparse.prune_many([(payload[n]["params"], payload[n]["masks"], budget_source[n]) for n in names], mode)
    return {**payload, **{n: {"params": p, "masks": m} for n, (p, m) in zip(names, pruned)}}


def with_sparse_training(strategy: Strategy, prune_mode: str = "layer") -> Strategy:
    def prune(global_payload, payloads):
        budgets = {n: budgets_from(e["masks"]) for n, e in payloads.items() if is_network(e)}
        return prune_payload(global_payload, budgets, prune_mode)

    def download(client, global_payload, server):
        before = client.agent
        client = strategy.download(client, global_payload, server)
        return client.replace(agent=resync_masks(before, client.agent))

    return strategy._replace(
        name=f"st+{strategy.name}",
        prune=prune,
        download=download,
        doc={**strategy.doc, "st_prune": prune_mode},
    )


def resync_masks(before: AgentState, after: AgentState) -> AgentState:
    """After adopting downloaded masks: Adam moments to 0 wherever a network's mask changed, and the
    targets gated by the new masks."""
    nets = {n: getattr(after, n) for n in NETWORKS if getattr(after, n) is not None}
    keep = {n: jax.tree.map(jnp.equal, getattr(before, n).masks, net.masks) for n, net in nets.items()}
    return adopt_masks(after, nets, keep)
