"""Sparse-training operations as pure functions (design.md §2.3).

A *layer* is the trailing (n_in, n_out) matrix of a kernel leaf; leading axes (stacked critics) are
independent layers. Masks are boolean leaves of the Flax "masks" collection, one per kernel, same shape.
Counts that change between calls (drop counts, top-k budgets) are traced values: nothing recompiles.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import traverse_util

Tree = Any


# --- Erdős–Rényi initialisation -------------------------------------------------------------------

def er_xi(sparsity: float, hidden: int) -> float:
    """xi = (1 - S) * H / 2, so that a square hidden layer of width H has sparsity S."""
    return (1.0 - sparsity) * hidden / 2.0


def er_count(n_in: int, n_out: int, xi: float) -> int:
    """k = round(min(1, xi (n_in + n_out) / (n_in n_out)) * n_in n_out) active connections."""
    n = n_in * n_out
    p = min(1.0, xi * (n_in + n_out) / n)
    return int(round(p * n))


def er_mask(key: jax.Array, shape: tuple[int, int], xi: float) -> jax.Array:
    """A boolean mask with exactly `er_count` active entries at uniformly random positions."""
    n_in, n_out = shape
    k = er_count(n_in, n_out, xi)
    if k == n_in * n_out:
        return jnp.ones(shape, bool)
    perm = jax.random.permutation(key, n_in * n_out)
    return jnp.zeros(n_in * n_out, bool).at[perm[:k]].set(True).reshape(shape)


# --- helpers over (params, masks) ------------------------------------------------------------------

def _flat(tree: Tree) -> dict[tuple, Any]:
    return traverse_util.flatten_dict(tree)


def _unflat(flat: dict[tuple, Any]) -> Tree:
    return traverse_util.unflatten_dict(flat)


def apply_masks(params: Tree, masks: Tree) -> Tree:
    """Zero every kernel entry outside its mask; leaves without a mask (biases) are unchanged."""
    fp, fm = _flat(params), _flat(masks)
    return _unflat({k: (v * fm[k].astype(v.dtype) if k in fm else v) for k, v in fp.items()})


def params_like(params: Tree, masks: Tree, fill: Any) -> Tree:
    """A params-shaped tree: mask leaves where a mask exists, `fill`-valued arrays elsewhere."""
    fp, fm = _flat(params), _flat(masks)
    return _unflat({k: (fm[k] if k in fm else jnp.full(v.shape, fill, bool)) for k, v in fp.items()})


def reset_moments(opt_state: Any, params: Tree, keep: Tree) -> Any:
    """Set every params-shaped part of an optimizer state (Adam's mu and nu) to 0 where `keep` (a
    masks-shaped boolean tree) is False; counters and other state are left alone."""
    keep = params_like(params, keep, True)
    structure = jax.tree.structure(params)
    is_moment = lambda node: jax.tree.structure(node) == structure

    def fix(node):
        if is_moment(node):
            return jax.tree.map(lambda s, k: jnp.where(k, s, jnp.zeros_like(s)), node, keep)
        return node

    return jax.tree.map(fix, opt_state, is_leaf=is_moment)


def _order_key(x: jax.Array) -> jax.Array:
    """float32 -> uint32 with the same order (-0.0 taken as 0.0, so that equal values get equal keys)."""
    bits = jax.lax.bitcast_convert_type(jnp.where(x == 0, 0.0, x).astype(jnp.float32), jnp.uint32)
    negative = (bits >> 31).astype(bool)
    return jnp.where(negative, ~bits, bits | jnp.uint32(1 << 31))


def smallest_k(scores: jax.Array, k: jax.Array) -> jax.Array:
    """Boolean mask of the k smallest entries of a 1-D array; ties go to the lower index (the order of a
    stable argsort). k is traced.

    A radix select rather than a sort: the k-th smallest key is found bit by bit, 32 counting passes over
    the array, then one cumsum orders the ties. Sorting 65K weights took ~10x longer on CPU, and on GPUs
    a sort is a long chain of passes too; this runs at every aggregation of ST and every drop/grow."""
    key = _order_key(scores)

    def bit(i, kth):  # invariant: fewer than k keys lie below kth; the answer is in [kth, kth + 2 step)
        step = jnp.uint32(1) << (31 - i).astype(jnp.uint32)
        return jnp.where(jnp.sum(key <= kth + (step - 1)) < k, kth + step, kth)

    kth = jax.lax.fori_loop(0, 32, bit, jnp.uint32(0))
    below = key < kth
    ties = key == kth
    tie_rank = jnp.cumsum(ties) - 1
    return (k > 0) & (below | (ties & (tie_rank < k - jnp.sum(below))))


# --- drop / grow --------------------------------------------------------------------------------------

def drop_grow_layer(key: jax.Array, kernel: jax.Array, mask: jax.Array, fraction: jax.Array):
    """Drop the N lowest-|w| active connections, grow N at random among inactive positions (not the
    ones just dropped), with N = min(round(fraction * active), inactive). New weights are 0.

    Shapes: kernel, mask (*lead, n_in, n_out). Returns (kernel, mask, changed)."""
    lead_size = math.prod(kernel.shape[:-2])
    keys = jax.random.split(key, lead_size)

    def one(k, w, m):
        active = m.sum()
        n = jnp.minimum(jnp.round(fraction * active).astype(active.dtype), m.size - active)
        dropped = m & smallest_k(jnp.where(m, jnp.abs(w), jnp.inf), n)
        grown = ~m & smallest_k(jnp.where(m, jnp.inf, jax.random.uniform(k, w.shape)), n)
        new_mask = (m & ~dropped) | grown
        return jnp.where(new_mask & ~grown, w, 0.0), new_mask, dropped | grown

    lead = kernel.shape[:-2]
    flat_k = keys.reshape((lead_size,) + keys.shape[1:])
    flat = [a.reshape((lead_size, -1)) for a in (kernel, mask)]
    outs = jax.vmap(one)(flat_k, *flat)
    return tuple(o.reshape(lead + kernel.shape[-2:]) for o in outs)


def drop_grow(key: jax.Array, params: Tree, masks: Tree, fraction: jax.Array) -> tuple[Tree, Tree, Tree]:
    """Drop/grow every masked kernel. Returns (params, masks, changed) where `changed` is masks-shaped."""
    fp, fm = _flat(params), _flat(masks)
    keys = jax.random.split(key, len(fm))
    new_p, new_m, changed = dict(fp), {}, {}
    for k_, path in zip(keys, sorted(fm)):
        new_p[path], new_m[path], changed[path] = drop_grow_layer(k_, fp[path], fm[path], fraction)
    return _unflat(new_p), _unflat(new_m), _unflat(changed)


def drop_fraction_at(fraction: float, schedule: str, step: jax.Array, total: int) -> jax.Array:
    """Constant, or cosine-decayed from `fraction` to 0 over `total` gradient steps (RigL)."""
    if schedule == "constant":
        return jnp.asarray(fraction, jnp.float32)
    progress = jnp.clip(step / max(total, 1), 0.0, 1.0)
    return fraction * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))


# --- top-k pruning -----------------------------------------------------------------------------------

def prune_layer(kernel: jax.Array, k: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Keep the k largest-|w| entries of each layer (ties: lower index). k: int of shape kernel.shape[:-2]."""
    k = jnp.broadcast_to(jnp.asarray(k), kernel.shape[:-2]).reshape(-1)

    def one(w, kk):
        keep = smallest_k(-jnp.abs(w), kk)
        return jnp.where(keep, w, 0.0), keep

    flat = kernel.reshape((k.size, -1))
    w, keep = jax.vmap(one)(flat, k)
    return w.reshape(kernel.shape), keep.reshape(kernel.shape)


def prune(params: Tree, masks: Tree, budgets: Tree, mode: str = "layer") -> tuple[Tree, Tree]:
    """Top-k magnitude pruning of every masked kernel back to its budget.

    `budgets` is masks-shaped with int leaves of shape kernel.shape[:-2] (per layer). `mode="global"`
    ranks all masked kernels together against the total budget. Returns (params, masks)."""
    fp, fm, fb = _flat(params), _flat(masks), _flat(budgets)
    paths = sorted(fm)
    new_p, new_m = dict(fp), {}
    if mode == "layer":
        for path in paths:
            new_p[path], new_m[path] = prune_layer(fp[path], fb[path])
    elif mode == "global":
        sizes = [fp[p].size for p in paths]
        flat = jnp.concatenate([fp[p].reshape(-1) for p in paths])
        total = sum(jnp.sum(fb[p]) for p in paths)
        keep = smallest_k(-jnp.abs(flat), total)
        offset = 0
        for path, size in zip(paths, sizes):
            kp = keep[offset : offset + size].reshape(fp[path].shape)
            new_p[path], new_m[path] = jnp.where(kp, fp[path], 0.0), kp
            offset += size
    else:
        raise ValueError(f"prune mode: got {mode!r}; allowed: layer, global")
    return _unflat(new_p), _unflat(new_m)


# --- reports -----------------------------------------------------------------------------------------

def layer_counts(masks: Tree) -> Tree:
    """Active connections per layer: int leaves of shape kernel.shape[:-2]."""
    return jax.tree.map(lambda m: jnp.sum(m, axis=(-2, -1)), masks)


def sparsity_report(masks: Tree) -> dict[str, float]:
    """Per-layer sparsity ('/'-joined path) and the whole model's ('total'), from concrete masks."""
    report, active, size = {}, 0, 0
    for path, m in sorted(_flat(masks).items()):
        a, n = int(jnp.sum(m)), m.size
        report["/".join(path)] = 1.0 - a / n
        active, size = active + a, size + n
    report["total"] = 1.0 - active / max(size, 1)
    return report
