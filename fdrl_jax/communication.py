"""Honest communication accounting: bytes of a payload, dense and in a sparse encoding.

Dense: every entry at its dtype. Sparse: for each masked kernel, the active values (and any non-zero
outside the mask, with the mask then as bits) plus their positions, as whichever is smaller of a bitmask
(n/8 bytes) or index list (2 bytes an index up to 65,536 entries, 4 above); unmasked leaves (biases,
distillation targets, ...) are sent dense in both encodings. `fdrl_jax.flower.codec` sends this encoding.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import traverse_util

from fdrl_jax.strategies.base import is_network


def tree_bytes(tree) -> int:
    """Bytes of every array leaf of `tree` at its dtype."""
    return sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))


def payload_bytes(payload: dict) -> tuple[jax.Array, jax.Array]:
    """(dense bytes, sparse-encoded bytes) of one client's payload. Traced: counts come from the masks."""
    dense, sparse = 0, jnp.zeros((), jnp.float32)
    for entry in payload.values():
        if not is_network(entry):
            dense += tree_bytes(entry)
            sparse = sparse + tree_bytes(entry)
            continue
        params = traverse_util.flatten_dict(entry["params"])
        masks = traverse_util.flatten_dict(entry["masks"])
        for path, p in params.items():
            dense += p.size * p.dtype.itemsize
            if path not in masks:
                sparse = sparse + p.size * p.dtype.itemsize
                continue
            # the kept values: inside the mask, and any non-zero outside it (AFedPG's change of a dropped
            # weight), which then also needs the mask itself as bits
            support = masks[path] | (p != 0)
            nnz = jnp.sum(support).astype(jnp.float32)
            per_layer = p.shape[-2] * p.shape[-1]
            index_bytes = 2 if per_layer <= 65536 else 4
            layers = p.size // per_layer
            bits = layers * -(-per_layer // 8)
            positions = jnp.minimum(bits, nnz * index_bytes)
            mask_bits = jnp.where(jnp.any(support & ~masks[path]), bits, 0)
            sparse = sparse + nnz * p.dtype.itemsize + positions + mask_bits
    return jnp.asarray(dense, jnp.float32), sparse
