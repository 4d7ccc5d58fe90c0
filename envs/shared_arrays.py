"""Named NumPy arrays in one block of shared memory: made by one process, attached by name in its workers.

A worker that steps a share of a batch reads its inputs from and writes its outputs to the block, so that
a call's messages carry a few numbers instead of pickled arrays.
"""
from __future__ import annotations

import sys
from multiprocessing import resource_tracker, shared_memory

import numpy as np

_ALIGN = 64  # each array starts on a cache line

Specs = tuple[tuple[str, tuple[int, ...], str], ...]  # (name, shape, dtype) of each array, picklable


def _offsets(specs: Specs) -> tuple[list[int], int]:
    offsets, size = [], 0
    for _, shape, dtype in specs:
        offsets.append(size)
        size += -(-int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize // _ALIGN) * _ALIGN
    return offsets, max(size, _ALIGN)


def _attached(name: str) -> shared_memory.SharedMemory:
    """The block `name`, attached without registering it with the resource tracker: its maker registers
    and unlinks it, and Python before 3.13 registers an attached block as if the attacher had made it
    (a warning, or the block freed, when the attacher ends)."""
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name, track=False)
    register = resource_tracker.register
    resource_tracker.register = lambda *args, **kwargs: None
    try:
        return shared_memory.SharedMemory(name)
    finally:
        resource_tracker.register = register


class SharedArrays:
    """`arrays[name]`: the arrays of `specs` in one shared block. `SharedArrays(specs)` makes the block
    (and unlinks it on `close`); `SharedArrays(specs, name)` attaches to one made elsewhere."""

    def __init__(self, specs: Specs, name: str | None = None):
        offsets, size = _offsets(specs)
        self.specs, self._owner = specs, name is None
        self._block = shared_memory.SharedMemory(create=True, size=size) if name is None else _attached(name)
        self.arrays = {key: np.ndarray(shape, dtype, buffer=self._block.buf, offset=offset)
                       for (key, shape, dtype), offset in zip(specs, offsets)}

    @property
    def name(self) -> str:
        return self._block.name

    def close(self) -> None:
        """Drops the arrays and the mapping (a view taken of them must be gone); the maker unlinks the block."""
        self.arrays = {}
        self._block.close()
        if self._owner:
            self._block.unlink()
