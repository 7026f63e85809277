"""Tells a run that has stopped making env steps from one that is slow: `der run` warns once the learner's
progress rows show no new agent env step for `after_s` seconds of the run, with the rate control's
counters that say who is waiting for whom (inserts the shards deferred, samples they refused, the
learner's updates). Pure: it reads progress rows (progress.csv's fields) and returns text."""

from __future__ import annotations

import math
from typing import Any

STALL_AFTER_S = 120.0  # six 20 s iterations: longer than any pause of a healthy run seen here


def _num(row: dict[str, Any], key: str) -> float:
    """The row's value for key as a float; NaN where it is missing or not a number."""
    value = row.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


class StallWatch:
    """Fed every progress row in order; `observe` returns a warning once per stall (the first row that
    is `after_s` past the last row with new env steps), and None otherwise. A stall ends, and a later
    one is reported again, when env steps move."""

    def __init__(self, after_s: float = STALL_AFTER_S):
        if not (math.isfinite(after_s) and after_s > 0):
            raise ValueError(f"after_s must be finite and > 0, got {after_s!r}")
        self.after_s = after_s
        self._steps = math.nan
        self._since = math.nan
        self._warned = False
        self.stalls = 0

    def observe(self, row: dict[str, Any]) -> str | None:
        steps, t = _num(row, "env_steps"), _num(row, "time_s")
        if math.isnan(steps) or math.isnan(t):
            return None
        if math.isnan(self._steps) or steps > self._steps:
            self._steps, self._since, self._warned = steps, t, False
            return None
        if self._warned or t - self._since < self.after_s:
            return None
        self._warned = True
        self.stalls += 1
        counts = ", ".join(
            f"{name} {_num(row, key):,.0f}"
            for key, name in (("inserts_deferred", "inserts deferred by the shards"),
                              ("samples_refused", "samples refused"), ("learner_updates", "learner updates"))
            if not math.isnan(_num(row, key))
        )  # fmt: skip
        return (
            f"no new env steps for {t - self._since:.0f} s (still {steps:,.0f} at t={t:.0f} s): the actors "
            f"are waiting or gone{f' ({counts})' if counts else ''}; see the actor and replay logs"
        )
