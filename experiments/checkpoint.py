"""Checkpoints of a run group's whole round state with orbax-checkpoint (no pickle).

What is saved is the `FedState` of all runs (params, masks, optimizer states, replay buffers, episode
states, strategy state, PRNG keys) plus the next round to run. Typed PRNG keys are stored as their raw
key data and wrapped again on restore. Saves are atomic (orbax writes to a temporary folder and renames),
and only the newest `keep` checkpoints are kept, so an interrupted save never replaces the last good one.
"""
from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp


def _is_key(x: Any) -> bool:
    """A typed PRNG key array, or the shape of one."""
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key)


def _key_impl(like: Any) -> Any:
    """The PRNG implementation of a key array or of its `jax.ShapeDtypeStruct` (key_impl takes arrays only)."""
    if isinstance(like, jax.Array):
        return jax.random.key_impl(like)
    found = []
    jax.eval_shape(lambda k: found.append(jax.random.key_impl(k)), like)
    return found[0]


def to_saveable(state: Any) -> Any:
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_key(x) else x, state)


def from_saveable(raw: Any, like: Any) -> Any:
    return jax.tree.map(lambda r, l: jax.random.wrap_key_data(r, impl=_key_impl(l)) if _is_key(l) else r, raw, like)


def saveable_shapes(like: Any) -> Any:
    """What `to_saveable(like)` would be, as `jax.ShapeDtypeStruct`s with `like`'s shardings; `like` may be
    arrays or shapes, so a state can be restored without first building one."""
    shapes = jax.eval_shape(to_saveable, like)
    return jax.tree.map(lambda s, l: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=getattr(l, "sharding", None)),
                        shapes, like)


def _drop_stray_callbacks() -> None:
    """When one array of a checkpoint cannot be read, the restore raises at once, and the reads still in
    flight finish in tensorstore's threads and call back into the asyncio loop that orbax has already
    closed: hundreds of "Event loop is closed" tracebacks on stderr, after the one error that matters.
    Those, and only those, are dropped (the hook is installed once and chains to the one it replaced)."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_stray_callbacks", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        stray = isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"
        if not (stray and threading.current_thread() is not threading.main_thread()):
            previous(unraisable)

    hook.drops_stray_callbacks = True
    sys.unraisablehook = hook


class Checkpoints:
    """`save(next_round, state)`, `latest()` and `restore(like)` over one folder."""

    def __init__(self, folder: str | Path, keep: int = 2):
        self.folder = Path(folder).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=False, create=True)
        self.manager = ocp.CheckpointManager(self.folder, options=options)

    def save(self, next_round: int, state: Any) -> None:
        if next_round in self.manager.all_steps():  # resumed from an older one (the newer was unreadable)
            self.manager.delete(next_round)
        self.manager.save(next_round, args=ocp.args.StandardSave(to_saveable(state)), force=True)
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        """The next round to run of the newest checkpoint, or None."""
        return self.manager.latest_step()

    def restore(self, like: Any, step: int | None = None) -> tuple[int, Any]:
        """(next round, state) of checkpoint `step` (default: the newest), shaped and placed like `like`
        (arrays, or `jax.ShapeDtypeStruct`s with shardings: no state need exist before the restore)."""
        step = self.latest() if step is None else step
        _drop_stray_callbacks()  # before the read: the callbacks come as soon as it fails
        raw = self.manager.restore(step, args=ocp.args.StandardRestore(saveable_shapes(like)))
        return step, from_saveable(raw, like)

    def close(self) -> None:
        self.manager.close()
