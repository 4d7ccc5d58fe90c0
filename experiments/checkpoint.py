"""Checkpoints of a run group's whole round state with orbax-checkpoint (no pickle).

What is saved is the `FedState` of all runs (params, masks, optimizer states, replay buffers, episode
states, strategy state, PRNG keys) plus the next round to run. Typed PRNG keys are stored as their raw
key data and wrapped again on restore. Saves are atomic (orbax writes to a temporary folder and renames),
and only the newest `keep` checkpoints are kept, so an interrupted save never replaces the last good one.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp


def _is_key(x: Any) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_saveable(state: Any) -> Any:
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, state)


def from_saveable(raw: Any, like: Any) -> Any:
    return jax.tree.map(lambda r, l: jax.random.wrap_key_data(r, impl=jax.random.key_impl(l)) if _is_key(l) else r,
                        raw, like)


class Checkpoints:
    """`save(next_round, state)`, `latest()` and `restore(like)` over one folder."""

    def __init__(self, folder: str | Path, keep: int = 2):
        self.folder = Path(folder).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=True)
        self.manager = ocp.CheckpointManager(self.folder, options=options)

    def save(self, next_round: int, state: Any) -> None:
        self.manager.save(next_round, args=ocp.args.StandardSave(to_saveable(state)), force=True)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        """The next round to run of the newest checkpoint, or None."""
        return self.manager.latest_step()

    def restore(self, like: Any, step: int | None = None) -> tuple[int, Any]:
        """(next round, state) of checkpoint `step` (default: the newest), shaped like `like`."""
        step = self.latest() if step is None else step
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, to_saveable(like))
        raw = self.manager.restore(step, args=ocp.args.StandardRestore(abstract))
        return step, from_saveable(raw, like)

    def close(self) -> None:
        self.manager.close()
