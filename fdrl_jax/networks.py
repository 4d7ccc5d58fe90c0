"""Sparse Flax networks: every kernel is gated by a boolean mask kept in the "masks" collection.

Variables of a network are `{"params": ..., "masks": ...}`; the optimizer only ever sees "params", and
the forward pass uses `kernel * mask`, so no gradient reaches an inactive weight. `xi=None` is dense.
Initialise with `rngs={"params": k1, "masks": k2}`.
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from fdrl_jax.sparse import apply_masks, er_mask

# PyTorch's nn.Linear weight init (what TD3's reference code uses): U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
_torch_like = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class SparseDense(nn.Module):
    features: int
    xi: float | None = None  # ER density parameter; None = dense

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        shape = (x.shape[-1], self.features)
        kernel = self.param("kernel", _torch_like, shape)
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if self.xi is None:
            init = lambda: jnp.ones(shape, bool)
        else:
            init = lambda: er_mask(self.make_rng("masks"), shape, self.xi)
        mask = self.variable("masks", "kernel", init)
        return x @ (kernel * mask.value.astype(kernel.dtype)) + bias


class SparseMLP(nn.Module):
    """ReLU MLP; returns (output, last hidden features)."""

    widths: Sequence[int]
    out: int
    xi: float | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for w in self.widths:
            x = nn.relu(SparseDense(w, self.xi)(x))
        return SparseDense(self.out, self.xi)(x), x


class Actor(nn.Module):
    """pi(s) = head(phi(s)), tanh-bounded. Returns (action (..., act_dim), phi (..., hidden))."""

    act_dim: int
    max_action: float
    hidden: int = 256
    xi: float | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        pre, phi = SparseMLP((self.hidden, self.hidden), self.act_dim, self.xi)(obs)
        return self.max_action * jnp.tanh(pre), phi


class QNetwork(nn.Module):
    """Q(s, a) -> (...,)."""

    hidden: int = 256
    xi: float | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        q, _ = SparseMLP((self.hidden, self.hidden), 1, self.xi)(jnp.concatenate([obs, action], -1))
        return q[..., 0]


class Features(nn.Module):
    """ReLU layers without an output layer: x -> relu(W_1 x) -> ... (the last hidden activations)."""

    widths: Sequence[int]
    xi: float | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for w in self.widths:
            x = nn.relu(SparseDense(w, self.xi)(x))
        return x


class SplitQNetwork(nn.Module):
    """SCCD's split critic: a local feature block (s, a) -> H -> H ("features", never sent) and a shared
    head H -> H -> 1 ("head"). The two sub-trees apply on their own as `Features` and `SparseMLP`."""

    hidden: int = 256
    xi: float | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        features = Features((self.hidden, self.hidden), self.xi, name="features")(jnp.concatenate([obs, action], -1))
        q, _ = SparseMLP((self.hidden,), 1, self.xi, name="head")(features)
        return q[..., 0]


def double(q_network: type[nn.Module]) -> type[nn.Module]:
    """The two TD3 critics stacked on a leading axis of size 2 (one batched matmul for both). Its
    variables are `q_network`'s with that leading axis, so `critic[0]` applies as one network (Q1)."""
    return nn.vmap(
        q_network,
        variable_axes={"params": 0, "masks": 0},
        split_rngs={"params": True, "masks": True},
        in_axes=None,
        out_axes=0,
        axis_size=2,
    )


DoubleCritic = double(QNetwork)
DoubleSplitCritic = double(SplitQNetwork)


class AuxModel(nn.Module):
    """Auxiliary model theta-hat: concat[phi(s), s, a] -> H -> H -> 1 (paper Eq. 5)."""

    hidden: int = 256
    xi: float | None = None

    @nn.compact
    def __call__(self, phi: jax.Array, obs: jax.Array, action: jax.Array) -> jax.Array:
        out, _ = SparseMLP((self.hidden, self.hidden), 1, self.xi)(jnp.concatenate([phi, obs, action], -1))
        return out[..., 0]


def init_sparse(module: nn.Module, key: jax.Array, mask_key: jax.Array, *inputs) -> dict:
    """Initialise `{"params", "masks"}` with the kernels zeroed outside their masks."""
    variables = module.init({"params": key, "masks": mask_key}, *inputs)
    return {"params": apply_masks(variables["params"], variables["masks"]), "masks": variables["masks"]}
