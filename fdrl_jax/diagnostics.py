"""What a round records beyond its losses, to explain a global model that falls behind its clients: the
masks' agreement, what pruning removes, how far drop/grow moved each mask, the size of the actor's two
steps and of Q. All of it is reduced inside the compiled round; nothing syncs with the host per step.

`DIAGNOSTICS` names and documents every metric (the README's table and `fdrl report`'s figures read it).
A name with `/<network>` exists once per sparse network that the round has (actor, critic, aux; a payload's
networks for the server's metrics).
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import traverse_util

Tree = Any

DIAGNOSTICS = {
    "client_return": "return of each client's own actor after its local phase, before upload, on its own "
                     "evaluation environment (--diagnose-returns)",
    "eval_return_unpruned": "return of the global model before ST's top-k pruning: the aggregate itself "
                            "(--diagnose-returns, ST runs)",
    "prune_mass/": "share of the aggregate's kernel mass (sum of |w|) that top-k pruning removed (ST)",
    "mask_overlap_clients/": "share of a client's active connections that another client also holds, mean "
                             "over the other clients, at upload (ST)",
    "mask_overlap_global/": "share of a client's uploaded connections that the pruned global mask kept (ST)",
    "mask_changed/": "share of a client's active connections at upload that were not active when its local "
                     "phase began: what drop/grow moved in one round (ST)",
    "actor_step_norm": "L2 norm of the actor's Adam step, mean over the round's actor updates",
    "aux_step_norm": "L2 norm of the auxiliary step (theta-bar - theta, Eq. 5), mean over the round's actor "
                     "updates (AM)",
    "q_abs_max": "largest |Q| of either critic on a training batch during the round (the maximum over "
                 "steps and clients)",
}
MAX_REDUCED = ("q_abs_max",)  # reduced by the maximum (over steps, clients), not the mean


def family(name: str) -> str | None:
    """The `DIAGNOSTICS` entry that metric `name` is one of (`prune_mass/` for `prune_mass/actor`), or None."""
    if name in DIAGNOSTICS:
        return name
    return next((p for p in DIAGNOSTICS if p.endswith("/") and name.startswith(p)), None)


def is_diagnostic(name: str) -> bool:
    return family(name) is not None


def tree_norm(tree: Tree) -> jax.Array:
    """The L2 norm of all leaves of `tree` together: one reduction over their concatenation (which XLA
    fuses into it), not one per leaf, since it runs at every update."""
    flat = jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in jax.tree.leaves(tree)])
    return jnp.sqrt(jnp.sum(jnp.square(flat)))


def step_norm(before: Tree, after: Tree) -> jax.Array:
    """||after - before|| over all leaves."""
    return tree_norm(jax.tree.map(jnp.subtract, after, before))


def _count(x: jax.Array, axes=None) -> jax.Array:
    return jnp.sum(x.astype(jnp.float32), axis=axes)


def mask_changed(before: Tree, after: Tree) -> jax.Array:
    """Share of `after`'s active connections (all kernels of one network) that `before` did not hold."""
    new = sum(_count(a & ~b) for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(before)))
    return new / jnp.maximum(sum(_count(a) for a in jax.tree.leaves(after)), 1.0)


def mask_overlaps(stacked: Tree, global_masks: Tree) -> tuple[jax.Array, jax.Array]:
    """(each client's overlap with the others, with the global mask), both (K,), from the clients' masks of
    one network (leaves with a leading K) and the global mask: for client i,
    mean_{j != i} |M_i & M_j| / |M_i| and |M_i & M_g| / |M_i|."""
    leaves, glob = jax.tree.leaves(stacked), jax.tree.leaves(global_masks)
    k = leaves[0].shape[0]
    per_client = lambda x: _count(x, tuple(range(1, x.ndim)))
    active = sum(per_client(m) for m in leaves)
    holders = [_count(m, 0) for m in leaves]  # clients holding each position
    shared = sum(per_client(m * (h - 1.0)) for m, h in zip(leaves, holders))  # sum_j != i |M_i & M_j|
    kept = sum(per_client(m & g) for m, g in zip(leaves, glob))
    safe = jnp.maximum(active, 1.0)
    return shared / (safe * max(k - 1, 1)), kept / safe


def pruned_mass(unpruned: Tree, pruned: Tree, masks: Tree) -> jax.Array:
    """Share of sum |w| over the masked kernels of `unpruned` that is gone (zeroed) in `pruned`."""
    flat_u, flat_p = traverse_util.flatten_dict(unpruned), traverse_util.flatten_dict(pruned)
    paths = traverse_util.flatten_dict(masks)
    total = sum(jnp.sum(jnp.abs(flat_u[p])) for p in paths)
    removed = sum(jnp.sum(jnp.where(flat_p[p] == 0, jnp.abs(flat_u[p]), 0.0)) for p in paths)
    return removed / jnp.maximum(total, jnp.finfo(jnp.float32).tiny)
