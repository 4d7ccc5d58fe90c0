import jax
import jax.numpy as jnp
import numpy as np

from fdrl_jax.replay import Batch, replay_add, replay_init, replay_sample


def _t(i):
    return Batch(jnp.full(2, float(i)), jnp.full(1, -float(i)), jnp.asarray(float(i)), jnp.full(2, i + 0.5),
                 jnp.asarray(float(i % 2)))


def test_ring_buffer_wraps_and_samples_valid_entries():
    buf = replay_init(4, 2, 1)
    add = jax.jit(replay_add)
    for i in range(3):
        buf = add(buf, _t(i))
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    s = replay_sample(buf, jax.random.key(0), 256)
    assert set(np.asarray(s.reward).tolist()) == {0.0, 1.0, 2.0}
    for i in range(3, 7):
        buf = add(buf, _t(i))
    assert int(buf.size) == 4 and int(buf.ptr) == 3
    np.testing.assert_array_equal(buf.data.reward, [4.0, 5.0, 6.0, 3.0])  # the oldest overwritten first
    s = replay_sample(buf, jax.random.key(1), 256)
    assert set(np.asarray(s.reward).tolist()) == {3.0, 4.0, 5.0, 6.0}
    np.testing.assert_array_equal(s.obs[:, 0], s.reward)  # rows stay aligned
    np.testing.assert_array_equal(s.terminated, s.reward % 2)


def test_half_precision_buffer_halves_bytes_and_samples_float32():
    from fdrl_jax.communication import tree_bytes

    full, half = replay_init(8, 3, 1), replay_init(8, 3, 1, jnp.bfloat16)
    assert tree_bytes(full.data) == 8 * (3 + 1 + 1 + 3 + 1) * 4 and tree_bytes(half.data) == tree_bytes(full.data) // 2
    half = replay_add(half, Batch(jnp.array([1.0, 0.1, 3.0]), jnp.array([-0.5]), jnp.asarray(2.0),
                                  jnp.array([1.0, 0.2, 3.0]), jnp.asarray(0.0)))
    s = replay_sample(half, jax.random.key(0), 4)
    assert s.obs.dtype == jnp.float32
    # 0.1 is not a bfloat16: stored rounded to 8 bits of mantissa (0.10009765625); 1, 3, -0.5 exactly
    np.testing.assert_array_equal(s.obs[0], np.array([1.0, 0.10009765625, 3.0], np.float32))
    np.testing.assert_array_equal(s.action[:, 0], -0.5)
