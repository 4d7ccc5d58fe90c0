"""A per-client ring replay buffer held in the state pytree (vmapped over clients like the rest)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Batch:
    """Transitions, each field with a leading batch axis B: obs (B, obs_dim), action (B, act_dim),
    reward (B,), next_obs (B, obs_dim), terminated (B,) (1.0 on true termination, 0.0 otherwise,
    time-limit truncation included, so that truncated transitions bootstrap)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class ReplayBuffer:
    data: Batch  # capacity on the leading axis
    ptr: jax.Array  # next slot to write
    size: jax.Array  # valid entries

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[-1]


def replay_init(capacity: int, obs_dim: int, act_dim: int, dtype=jnp.float32) -> ReplayBuffer:
    z = lambda *s: jnp.zeros((capacity,) + s, dtype)
    data = Batch(z(obs_dim), z(act_dim), z(), z(obs_dim), z())
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def replay_add(buffer: ReplayBuffer, transition: Batch) -> ReplayBuffer:
    """Write one transition (fields without the batch axis), overwriting the oldest when full."""
    data = jax.tree.map(lambda d, x: d.at[buffer.ptr].set(x.astype(d.dtype)), buffer.data, transition)
    cap = buffer.capacity
    return ReplayBuffer(data, (buffer.ptr + 1) % cap, jnp.minimum(buffer.size + 1, cap))


def replay_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Batch:
    """Uniform sample with replacement among the valid entries (the buffer must hold at least one)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda d: d[idx].astype(jnp.float32), buffer.data)
