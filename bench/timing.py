"""Shared timing for the benches: the median rate over several rounds."""

from __future__ import annotations

import statistics
import time


def median_rate(fn, reps: int, rounds: int = 5) -> float:
    rates = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        rates.append(reps / (time.perf_counter() - t0))
    return statistics.median(rates)
