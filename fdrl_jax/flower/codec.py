"""Pytrees as named NumPy arrays, the form in which Flower's records carry them.

Every leaf travels under a stable name: its path in the tree, keys joined by "/" (`actor/params/
SparseMLP_0/SparseDense_0/kernel`), so that sender and receiver agree on what each array is without
relying on leaf order. Typed PRNG keys travel as their raw key data (`.../key#key`).

`encode(tree, sparse=True)` sends each masked kernel of a network entry (`{"params", "masks"}`) as its
kept values only (`...kernel#values`: those inside the mask, and any non-zero outside it) and their
positions, as whichever is smaller of a bitmask (`#bits`) or an index list (`#index`, uint16 up to 65,536
entries, uint32 above); the mask itself travels as bits only where it differs from those positions. This
is the encoding whose size `fdrl_jax.communication.payload_bytes` counts. A mask that keeps everything is
not sent at all.
`decode(arrays, like)` rebuilds the tree on the shapes and dtypes of `like`.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fdrl_jax.strategies.base import is_network

SEP = "/"


class CodecError(ValueError):
    """A record that does not match the tree it should rebuild: a missing, extra or misshapen array."""


def _key_name(key: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    raise TypeError(f"unsupported pytree key {key!r}")


def named_leaves(tree: Any) -> dict[str, Any]:
    """{name: leaf} of `tree`, in its leaf order; `None` leaves are absent, as in JAX."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    named = {SEP.join(_key_name(k) for k in path): leaf for path, leaf in flat}
    if len(named) != len(flat):
        raise ValueError("two leaves of the tree have the same name")
    return named


def is_key(x: Any) -> bool:
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def host_array(x: Any) -> np.ndarray:
    """A leaf on the host as NumPy: a typed PRNG key as its raw key data."""
    return np.asarray(jax.random.key_data(x) if is_key(x) else x)


def _network_kernels(tree: Any) -> dict[str, str]:
    """{name of a masked params leaf: name of its mask} over the network entries of a payload-like dict."""
    pairs = {}
    if not isinstance(tree, dict):
        return pairs
    for entry_name, entry in tree.items():
        if not is_network(entry):
            continue
        masks = named_leaves(entry["masks"])
        for name in named_leaves(entry["params"]):
            if name in masks:
                pairs[f"{entry_name}/params/{name}"] = f"{entry_name}/masks/{name}"
    return pairs


def _positions(mask: np.ndarray) -> tuple[str, np.ndarray]:
    """The smaller encoding of a mask's kept positions: ("bits", packed bits) or ("index", flat indices)."""
    per_layer = mask.shape[-2] * mask.shape[-1] if mask.ndim >= 2 else mask.size
    layers = mask.size // max(per_layer, 1)
    index_bytes = 2 if per_layer <= 65536 else 4
    kept = int(mask.sum())
    if layers * -(-per_layer // 8) <= kept * index_bytes:
        return "bits", np.packbits(mask.reshape(-1))
    return "index", np.flatnonzero(mask.reshape(-1)).astype(np.uint16 if mask.size <= 65536 else np.uint32)


def encode(tree: Any, sparse: bool = False) -> dict[str, np.ndarray]:
    """{name: array} of every leaf of `tree` (on the host). `sparse`: network kernels as kept values and
    positions (above); full masks are left out in either case."""
    named = named_leaves(tree)
    leaves = {n: host_array(x) for n, x in named.items()}
    out = {}
    kernels = _network_kernels(tree)
    masks = set(kernels.values())
    for name, x in leaves.items():
        if name in masks:
            continue
        if name in kernels:
            mask = leaves[kernels[name]].astype(bool)
            if mask.all():
                out[name] = x
            elif sparse:  # the kept values, and any value outside the mask (AFedPG's change of a dropped weight)
                support = mask | (x != 0)
                kind, positions = _positions(support)
                out[f"{name}#values"], out[f"{name}#{kind}"] = x[support], positions
                if not np.array_equal(support, mask):
                    out[f"{kernels[name]}#bits"] = np.packbits(mask.reshape(-1))
            else:
                out[name], out[f"{kernels[name]}#bits"] = x, np.packbits(mask.reshape(-1))
            continue
        out[f"{name}#key" if is_key(named[name]) else name] = x
    return out


def _key_impl(leaf: Any) -> Any:
    """The PRNG implementation of a key array or of a `jax.ShapeDtypeStruct` of keys (its dtype holds it)."""
    return leaf.dtype._impl if isinstance(leaf, jax.ShapeDtypeStruct) else jax.random.key_impl(leaf)


def _positions_of(arrays: dict, name: str, shape: tuple) -> np.ndarray | None:
    """The positions that a sparse-encoded kernel's values go to, or None for a kernel sent whole."""
    size = int(np.prod(shape))
    if f"{name}#bits" in arrays:
        return np.unpackbits(arrays[f"{name}#bits"], count=size).astype(bool).reshape(shape)
    if f"{name}#index" in arrays:
        positions = np.zeros(size, bool)
        positions[arrays[f"{name}#index"].astype(np.int64)] = True
        return positions.reshape(shape)
    return None


def _mask_of(arrays: dict, kernel: str, mask_name: str, shape: tuple) -> np.ndarray:
    """A mask sent as bits, else the positions of its kernel's values, else full."""
    if f"{mask_name}#bits" in arrays:
        return np.unpackbits(arrays[f"{mask_name}#bits"], count=int(np.prod(shape))).astype(bool).reshape(shape)
    positions = _positions_of(arrays, kernel, shape)
    return np.ones(shape, bool) if positions is None else positions


def _check(name: str, x: np.ndarray, like: Any) -> np.ndarray:
    if tuple(x.shape) != tuple(like.shape):
        raise CodecError(f"{name}: shape {tuple(x.shape)}, expected {tuple(like.shape)}")
    return x.astype(like.dtype)


def encode_parts(parts: dict[str, Any], sparse: bool = False) -> dict[str, np.ndarray]:
    """Several trees as one set of arrays, each name behind its part's: {"global": tree} -> {"global/<leaf>"}."""
    return {f"{part}{SEP}{n}": a for part, tree in parts.items() for n, a in encode(tree, sparse).items()}


def part_of(arrays: dict[str, np.ndarray], part: str) -> dict[str, np.ndarray]:
    """The arrays of one part of `encode_parts`'s, named as `encode` names them."""
    prefix = part + SEP
    return {n[len(prefix):]: a for n, a in arrays.items() if n.startswith(prefix)}


def decode(arrays: dict[str, np.ndarray], like: Any) -> Any:
    """The tree of `like`'s structure, shapes and dtypes (arrays or `jax.ShapeDtypeStruct`s) from
    `encode`'s arrays; raises CodecError naming the first array that is missing, extra or misshapen."""
    template = named_leaves(like)
    kernels = _network_kernels(like)
    mask_of = {m: k for k, m in kernels.items()}
    used, values = set(), {}
    for name, leaf in template.items():
        if name in mask_of:  # rebuilt from its kernel's positions
            kernel = mask_of[name]
            shape = template[kernel].shape
            values[name] = _mask_of(arrays, kernel, name, shape).astype(leaf.dtype)
            used |= {f"{kernel}#bits", f"{kernel}#index", f"{name}#bits"}
        elif name in kernels and f"{name}#values" in arrays:
            positions = _positions_of(arrays, name, leaf.shape)
            if positions is None:
                raise CodecError(f"{name}#bits: missing (the positions of {name}#values)")
            dense = np.zeros(leaf.shape, leaf.dtype)
            kept = arrays[f"{name}#values"]
            if kept.size != int(positions.sum()):
                raise CodecError(f"{name}#values: {kept.size} values for {int(positions.sum())} kept positions")
            dense[positions] = kept
            values[name] = dense
            used.add(f"{name}#values")
        elif is_key(leaf):
            data = arrays.get(f"{name}#key")
            if data is None:
                raise CodecError(f"{name}#key: missing")
            values[name] = jax.random.wrap_key_data(data, impl=_key_impl(leaf))
            used.add(f"{name}#key")
        else:
            if name not in arrays:
                raise CodecError(f"{name}: missing")
            values[name] = _check(name, np.asarray(arrays[name]), leaf)
            used.add(name)
    if extra := sorted(set(arrays) - used):
        raise CodecError(f"{extra[0]}: not part of the expected tree")
    treedef = jax.tree.structure(like)
    return jax.tree.unflatten(treedef, [values[n] for n in template])


def wire_bytes(arrays: dict[str, np.ndarray]) -> int:
    """Bytes of the arrays as sent (their data, not the names or record framing)."""
    return sum(int(x.nbytes) for x in arrays.values())
