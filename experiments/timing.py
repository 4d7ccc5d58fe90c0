"""Timing of compiled calls, one way for every benchmark: one untimed warm-up call, then `repeats`
calls, each synchronised with `block_until_ready`; the median and the spread ((max - min) / median)."""
from __future__ import annotations

import statistics
import time
from typing import Any, Callable

import jax


def timed_calls(call: Callable[[], Any], repeats: int) -> list[float]:
    """Seconds of each of `repeats` calls of `call()` after one warm-up call; `call` returns what to wait on."""
    jax.block_until_ready(call())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    return times


def median_spread(times: list[float]) -> tuple[float, float]:
    median = statistics.median(times)
    return median, (max(times) - min(times)) / median
