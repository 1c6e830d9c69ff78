"""Timing summaries shared by every benchmark (one definition of min / median / p99 / max), and
the one thing every long loop does before it starts: :func:`freeze_long_lived`."""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["freeze_long_lived", "time_calls", "timing_stats"]


def timing_stats(values_ms: Iterable[float]) -> dict[str, float | None]:
    """``{"min_ms", "median_ms", "p99_ms", "max_ms"}`` of durations in milliseconds, rounded to
    1 us; all None when there are none."""
    arr = np.asarray(list(values_ms), dtype=float)
    if arr.size == 0:
        return {"min_ms": None, "median_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "min_ms": round(float(arr.min()), 3),
        "median_ms": round(float(np.median(arr)), 3),
        "p99_ms": round(float(np.percentile(arr, 99)), 3),
        "max_ms": round(float(arr.max()), 3),
    }


def time_calls(fn: Callable[[], object], *, repeats: int, warmup: int = 1) -> list[float]:
    """Wall time of ``repeats`` calls of ``fn()`` [ms], after ``warmup`` untimed calls."""
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats: must be an integer >= 1, got {repeats!r}")
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def freeze_long_lived() -> int:
    """Collect garbage once, then move every object alive now out of the cyclic collector's
    generations (``gc.freeze``): the full collections that a loop's allocations trigger (pybullet
    returns each ping's 8,192 ray hits as tuples) then scan only what was made since, not the
    whole setup. In the console's pool session with a 200k-point map they took 31 ms every ~5 s
    of loop, inside a 50 ms tick. Returns the number of objects frozen. Objects frozen here are
    still freed by reference counting; only cycles among them are never collected."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
