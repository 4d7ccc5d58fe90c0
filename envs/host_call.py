"""A pure host call that hands the host function XLA's own NumPy views: `jax.pure_callback` without the
re-wrapping of every argument.

`jax.pure_callback` puts each argument that XLA passes to the host back on JAX's CPU device as a
`jax.Array` (`device_put`) before calling the function, and runs it under a default-device context,
so that the function may call JAX. The MuJoCo pipeline's host step reads NumPy only, and at a few
environments that re-wrapping, not the physics, is most of the call (BENCHMARKS.md, "Where the env piece's
time goes"). `host_call` is the same operation for such functions: a pure primitive whose lowering
emits the same Python callback with the same sharding as `pure_callback`'s, calling the function on the
arrays as XLA hands them over, and whose vmap rule is `vmap_method="broadcast_all"`'s (every argument
gets the batch axis in front, broadcast where it had none). The results are the same bits: the host
function is the same and sees the same values.

The lowering uses JAX's own callback emitter (`jax._src.callback`), which is not public API; where the
installed JAX lacks it or its signature differs, or `FDRL_PURE_CALLBACK=1` is set (to time one against
the other), `host_call` is `jax.pure_callback` itself (`DIRECT` says which).
"""
from __future__ import annotations

import inspect
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.core import ShapedArray
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir


def _emitter():
    """JAX's callback emitter and its sharding of a callback, where they are as this module calls them."""
    if os.environ.get("FDRL_PURE_CALLBACK") == "1":
        return None
    try:
        from jax._src.callback import _callback_op_sharding, emit_python_callback
    except ImportError:
        return None
    needed = {"has_side_effect", "returns_token", "sharding"}
    if not needed <= set(inspect.signature(emit_python_callback).parameters):
        return None
    return emit_python_callback, _callback_op_sharding


_EMITTER = _emitter()
DIRECT = _EMITTER is not None
host_call_p = Primitive("fdrl_host_call")
host_call_p.multiple_results = True


def host_call(fn: Callable, shapes: tuple[jax.ShapeDtypeStruct, ...], *args) -> tuple[jax.Array, ...]:
    """`jax.pure_callback(fn, shapes, *args, vmap_method="broadcast_all")` for a `fn` of NumPy arrays
    returning a tuple of arrays; `fn` must be hashable (it is a parameter of the traced primitive)."""
    if not DIRECT:
        return tuple(jax.pure_callback(fn, tuple(shapes), *args, vmap_method="broadcast_all"))
    shapes = tuple(jax.ShapeDtypeStruct(s.shape, s.dtype) for s in shapes)
    return tuple(host_call_p.bind(*map(jnp.asarray, args), fn=fn, shapes=shapes))


def _abstract(*avals, fn, shapes):
    del avals, fn
    return [ShapedArray(s.shape, s.dtype) for s in shapes]


def _lowering(ctx, *operands, fn, shapes):
    emit, op_sharding = _EMITTER

    def call(*arrays):
        results = fn(*arrays)
        return tuple(np.asarray(r, s.dtype) for r, s in zip(results, shapes))

    sharding = op_sharding(ctx.module_context.axis_context, None, ctx.avals_out)
    results, _, _ = emit(ctx, call, None, list(operands), ctx.avals_in, ctx.avals_out, has_side_effect=False,
                         returns_token=False, sharding=sharding)
    return results


def _vmap(args, dims, fn, shapes):
    """broadcast_all: the batch axis in front of every argument and result."""
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    args = [jnp.broadcast_to(a, (size, *a.shape)) if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args, dims)]
    batched = tuple(jax.ShapeDtypeStruct((size, *s.shape), s.dtype) for s in shapes)
    return host_call_p.bind(*args, fn=fn, shapes=batched), [0] * len(shapes)


host_call_p.def_abstract_eval(_abstract)
batching.primitive_batchers[host_call_p] = _vmap
if DIRECT:
    mlir.register_lowering(host_call_p, _lowering, cacheable=False)
