"""What a device lets a process allocate, what a compiled program needs of it, and its running out."""
from __future__ import annotations

import contextlib
from typing import Callable

import jax


def device_memory_limit() -> int | None:
    """Bytes the backend lets this process allocate on one device; None where it does not say (CPU)."""
    try:
        return (jax.local_devices()[0].memory_stats() or {}).get("bytes_limit")
    except jax.errors.JaxRuntimeError:  # a backend without memory statistics
        return None


def program_bytes(compiled) -> int | None:
    """Device memory (per device) that a compiled program needs while it runs: its arguments, outputs
    and temporaries, less the outputs written over donated arguments; None where XLA does not say."""
    mem = compiled.memory_analysis()
    if mem is None:
        return None
    return int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
               - mem.alias_size_in_bytes)


def over_device_limit(compiled) -> tuple[int, int] | None:
    """(bytes needed, bytes allowed) per device where a compiled program needs more device memory than
    the device allows; None where it fits or either figure is unknown (CPU)."""
    need, limit = program_bytes(compiled), device_memory_limit()
    if need is None or limit is None or need <= limit:
        return None
    return need, limit


def out_of_memory(err: Exception) -> bool:
    """Whether a runtime error is the device running out of memory."""
    return isinstance(err, jax.errors.JaxRuntimeError) and "RESOURCE_EXHAUSTED" in str(err)


@contextlib.contextmanager
def on_out_of_memory(error: Callable[[], Exception]):
    """Raise `error()` instead of XLA's traceback when the device runs out of memory in the block."""
    try:
        yield
    except jax.errors.JaxRuntimeError as err:
        if not out_of_memory(err):
            raise
        raise error() from None
