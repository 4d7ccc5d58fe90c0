"""envs.host_call: the MuJoCo pipeline's host call equals `jax.pure_callback(..., vmap_method="broadcast_all")`
bit for bit, under jit and nested vmaps, and hands the host function NumPy arrays."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs import host_call as hc

SEEN = []


def _host(x, y, scale):
    SEEN.append(tuple(type(a) for a in (x, y, scale)))
    x, y, scale = np.asarray(x), np.asarray(y), np.asarray(scale)
    return (x * scale[..., None] + y.sum(-1, keepdims=True)).astype(np.float32), (x[..., :2] > 0).astype(np.uint32)


SHAPES = (jax.ShapeDtypeStruct((3,), jnp.float32), jax.ShapeDtypeStruct((2,), jnp.uint32))


def _nested(call):
    """runs x clients vmaps, `y` shared by the clients of a run and `scale` one per client."""
    inner = jax.vmap(lambda x, y, s: call(_host, SHAPES, x, y, s), in_axes=(0, None, 0))
    return jax.jit(jax.vmap(inner, in_axes=(0, 0, None)))


def test_the_direct_host_call_equals_pure_callback_bit_for_bit_and_passes_numpy_arrays():
    assert hc.DIRECT, "the installed JAX lacks the callback emitter that envs/host_call.py calls"
    x = jax.random.normal(jax.random.key(0), (2, 4, 3))
    y = jax.random.normal(jax.random.key(1), (2, 5))
    scale = jnp.arange(4.0) - 1.5
    pure = lambda fn, shapes, *a: jax.pure_callback(fn, shapes, *a, vmap_method="broadcast_all")
    want = _nested(pure)(x, y, scale)
    SEEN.clear()
    got = _nested(hc.host_call)(x, y, scale)
    assert SEEN == [(np.ndarray,) * 3]  # one call for all 8 clients, on the arrays as XLA hands them over
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert got[0].shape == (2, 4, 3) and got[1].dtype == jnp.uint32
    np.testing.assert_allclose(np.asarray(got[0][1, 2]), np.asarray(x[1, 2] * scale[2] + y[1].sum()), rtol=1e-6)


def test_fdrl_pure_callback_selects_jax_s_own_callback():
    code = "import envs.host_call as h; print(h.DIRECT)"
    env = {**os.environ, "FDRL_PURE_CALLBACK": "1"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
