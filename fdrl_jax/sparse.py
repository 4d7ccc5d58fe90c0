"""Sparse-training operations as pure functions (docs/design.md §2.3).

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
    the array, then one cumsum orders the ties. A sort is a long chain of passes on CPUs and GPUs alike,
    and this runs at every aggregation of ST and every drop/grow."""
    return smallest_k_rows([scores[None]], [jnp.reshape(k, (1,))])[0][0]


def smallest_k_rows(rows: list[jax.Array], ks: list[jax.Array]) -> list[jax.Array]:
    """`smallest_k` of every row of several (rows_i, n_i) score arrays, each row with its own k (ks[i]:
    (rows_i,)). Arrays of one length are stacked and selected together, and the 32 counting passes of all
    of them run in ONE loop: XLA compiles every loop and every array's operations on their own, and
    drop/grow and pruning held one select per layer of every network (their layers share a few lengths)."""
    if not rows:
        return []
    lengths = sorted({r.shape[1] for r in rows})
    groups = [[i for i, r in enumerate(rows) if r.shape[1] == n] for n in lengths]
    keys = [_order_key(jnp.concatenate([rows[i] for i in g])) for g in groups]
    ks = [jnp.concatenate([jnp.asarray(ks[i], jnp.int32) for i in g])[:, None] for g in groups]

    def bit(i, kths):
        step = jnp.uint32(1) << (31 - i).astype(jnp.uint32)
        return tuple(jnp.where(jnp.sum(key <= kth + (step - 1), axis=-1, keepdims=True) < k, kth + step, kth)
                     for key, kth, k in zip(keys, kths, ks))

    kths = jax.lax.fori_loop(0, 32, bit, tuple(jnp.zeros((key.shape[0], 1), jnp.uint32) for key in keys))
    out = [None] * len(rows)
    for g, key, kth, k in zip(groups, keys, kths, ks):
        picked, start = _below_or_tied(key, kth, k), 0
        for i in g:
            out[i], start = picked[start:start + rows[i].shape[0]], start + rows[i].shape[0]
    return out


def _below_or_tied(key: jax.Array, kth: jax.Array, k: jax.Array) -> jax.Array:
    """Given each row's k-th smallest key, its k smallest entries: every one below it, then the ties in
    index order (a stable argsort's order)."""
    below = key < kth
    ties = key == kth
    tie_rank = jnp.cumsum(ties, axis=-1) - 1
    return (k > 0) & (below | (ties & (tie_rank < k - jnp.sum(below, axis=-1, keepdims=True))))


# --- drop / grow --------------------------------------------------------------------------------------

def _rows(x: jax.Array) -> jax.Array:
    """A kernel-shaped array (*lead, n_in, n_out) as one row per layer: (prod(lead), n_in * n_out)."""
    return x.reshape((math.prod(x.shape[:-2]), -1))


def _drop_grow_scores(key: jax.Array, kernel: jax.Array, mask: jax.Array, fraction: jax.Array):
    """One kernel's (drop scores, grow scores, N) per layer row: |w| of the active (inf elsewhere),
    uniform draws at the inactive (inf elsewhere), N = min(round(fraction * active), inactive)."""
    m = _rows(mask)
    keys = jax.random.split(key, m.shape[0])
    active = m.sum(-1)
    n = jnp.minimum(jnp.round(fraction * active).astype(active.dtype), m.shape[1] - active)
    drop = jnp.where(m, jnp.abs(_rows(kernel)), jnp.inf)
    grow = jnp.where(m, jnp.inf, jax.vmap(lambda k: jax.random.uniform(k, (m.shape[1],)))(keys))
    return drop, grow, n


def _drop_grow_all(keys: list[jax.Array], kernels: list[jax.Array], masks: list[jax.Array], fraction: jax.Array):
    """`drop_grow_layer` of every (key, kernel, mask), with one `smallest_k_rows` for all of them."""
    scored = [_drop_grow_scores(k, w, m, fraction) for k, w, m in zip(keys, kernels, masks)]
    picks = smallest_k_rows([s[0] for s in scored] + [s[1] for s in scored], [s[2] for s in scored] * 2)
    out = []
    for kernel, mask, drop_pick, grow_pick in zip(kernels, masks, picks, picks[len(scored):]):
        m = _rows(mask)
        dropped, grown = m & drop_pick, ~m & grow_pick
        new_mask = (m & ~dropped) | grown
        new_w = jnp.where(new_mask & ~grown, _rows(kernel), 0.0)
        out.append(tuple(x.reshape(kernel.shape) for x in (new_w, new_mask, dropped | grown)))
    return out


def drop_grow_layer(key: jax.Array, kernel: jax.Array, mask: jax.Array, fraction: jax.Array):
    """Drop the N lowest-|w| active connections, grow N at random among inactive positions (not the
    ones just dropped), with N = min(round(fraction * active), inactive). New weights are 0.

    Shapes: kernel, mask (*lead, n_in, n_out). Returns (kernel, mask, changed)."""
    return _drop_grow_all([key], [kernel], [mask], fraction)[0]


def drop_grow_many(keys: list[jax.Array], params: list[Tree], masks: list[Tree], fraction: jax.Array
                   ) -> list[tuple[Tree, Tree, Tree]]:
    """`drop_grow` of several networks (one key each) with one select for all their layers."""
    flat = [(_flat(p), _flat(m)) for p, m in zip(params, masks)]
    paths = [sorted(fm) for _, fm in flat]
    layer_keys = [list(jax.random.split(key, len(ps))) for key, ps in zip(keys, paths)]
    done = iter(_drop_grow_all(sum(layer_keys, []), [fp[p] for (fp, _), ps in zip(flat, paths) for p in ps],
                               [fm[p] for (_, fm), ps in zip(flat, paths) for p in ps], fraction))
    out = []
    for (fp, _), ps in zip(flat, paths):
        new_p, new_m, changed = dict(fp), {}, {}
        for path in ps:
            new_p[path], new_m[path], changed[path] = next(done)
        out.append((_unflat(new_p), _unflat(new_m), _unflat(changed)))
    return out


def drop_grow(key: jax.Array, params: Tree, masks: Tree, fraction: jax.Array) -> tuple[Tree, Tree, Tree]:
    """Drop/grow every masked kernel. Returns (params, masks, changed) where `changed` is masks-shaped."""
    return drop_grow_many([key], [params], [masks], fraction)[0]


def drop_fraction_at(fraction: float, schedule: str, step: jax.Array, total: int) -> jax.Array:
    """Constant, or cosine-decayed from `fraction` to 0 over `total` gradient steps (RigL)."""
    if schedule == "constant":
        return jnp.asarray(fraction, jnp.float32)
    progress = jnp.clip(step / max(total, 1), 0.0, 1.0)
    return fraction * 0.5 * (1.0 + jnp.cos(jnp.pi * progress))


# --- top-k pruning -----------------------------------------------------------------------------------

def prune_layer(kernel: jax.Array, k: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Keep the k largest-|w| entries of each layer (ties: lower index). k: int of shape kernel.shape[:-2]."""
    params, masks = prune({"w": kernel}, {"w": jnp.ones(kernel.shape, bool)}, {"w": k})
    return params["w"], masks["w"]


def prune(params: Tree, masks: Tree, budgets: Tree, mode: str = "layer") -> tuple[Tree, Tree]:
    """Top-k magnitude pruning of every masked kernel back to its budget.

    `budgets` is masks-shaped with int leaves of shape kernel.shape[:-2] (per layer). `mode="global"`
    ranks all masked kernels together against the total budget. Returns (params, masks)."""
    return prune_many([(params, masks, budgets)], mode)[0]


def prune_many(nets: list[tuple[Tree, Tree, Tree]], mode: str = "layer") -> list[tuple[Tree, Tree]]:
    """`prune` of several (params, masks, budgets) networks with one select for all of them: a row per
    layer (`mode="layer"`) or per network (`"global"`, its kernels concatenated)."""
    if mode not in ("layer", "global"):
        raise ValueError(f"prune mode: got {mode!r}; allowed: layer, global")
    flat = [(_flat(p), sorted(_flat(m)), _flat(b)) for p, m, b in nets]
    rows, ks = [], []
    for fp, paths, fb in flat:
        if mode == "layer":
            rows += [-jnp.abs(_rows(fp[p])) for p in paths]
            ks += [jnp.broadcast_to(jnp.asarray(fb[p]), fp[p].shape[:-2]).reshape(-1) for p in paths]
        else:
            rows.append(-jnp.abs(jnp.concatenate([fp[p].reshape(-1) for p in paths]))[None])
            ks.append(jnp.reshape(sum(jnp.sum(fb[p]) for p in paths), (1,)))
    keeps = iter(smallest_k_rows(rows, ks))
    out = []
    for fp, paths, _ in flat:
        if mode == "layer":
            kept = {p: next(keeps).reshape(fp[p].shape) for p in paths}
        else:
            row, offset, kept = next(keeps)[0], 0, {}
            for p in paths:
                kept[p] = row[offset:offset + fp[p].size].reshape(fp[p].shape)
                offset += fp[p].size
        new_p = {**fp, **{p: jnp.where(kept[p], fp[p], 0.0) for p in paths}}
        out.append((_unflat(new_p), _unflat(kept)))
    return out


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
