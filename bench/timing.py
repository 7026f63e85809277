"""Shared timing for the benches: the median rate over several rounds."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def rate(fn: Callable[[], object], reps: int) -> float:
    """Calls per second of fn over one round of reps calls."""
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return reps / (time.perf_counter() - t0)


def median_rate(fn: Callable[[], object], reps: int, rounds: int = 5) -> float:
    return statistics.median(rate(fn, reps) for _ in range(rounds))


def interleaved_median_rates(
    fns: dict[str, Callable[[], object]], reps: int, rounds: int = 5, warmup: int = 0
) -> dict[str, float]:
    """Median calls/s of each fn, the rounds taken in turn (a, b, a, b, ...), after `warmup` untimed
    calls of each.

    On a shared machine a burst of load then hits every contender alike, instead of all rounds of
    whichever one ran during it; the ratio of the medians is what to read.
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    rates: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            rates[name].append(rate(fn, reps))
    return {name: statistics.median(r) for name, r in rates.items()}
