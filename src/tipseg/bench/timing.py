"""Wall-clock timing shared by the benchmarks: per-call times and their median after warm-up."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def times_ms(fn: Callable[[], object], warmup: int, runs: int) -> list[float]:
    """Wall times in ms of ``runs`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        times.append(1000.0 * (time.perf_counter() - t0))
    return times


def median_ms(fn: Callable[[], object], warmup: int, runs: int) -> float:
    """Median wall time in ms of ``runs`` calls of ``fn`` after ``warmup`` untimed calls."""
    return statistics.median(times_ms(fn, warmup, runs))
