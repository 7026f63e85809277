"""The range of Q the rewards allow, and a watch that says when a run's mean Q leaves it (issue 33).

Every stored n-step row reads Q(s, a) = R + c Q(s'), with c = discount * (1 - done) (the learner's TD
target). If |Q| <= M everywhere on the data, a row gives |Q(s, a)| <= |R| + c M, so at the worst row
M <= |R| / (1 - c): the largest |R| / (1 - c) over the rows bounds every Q a correct critic can hold on
them. It is max |r| / (1 - gamma) in n-step form (a row of m steps has |R| <= max |r| (1 - gamma^m) /
(1 - gamma)), and tighter where an episode ends (c = 0: |Q| = |R|). On point-insertion it is about 15;
a mean Q of hundreds is a critic diverging. Pure: numpy and the progress rows' numbers.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

MARGIN = 1.25  # |mean Q| above MARGIN x the bound is out of range (the bound itself is reachable)


def q_bound(reward: np.ndarray, done: np.ndarray, discount: np.ndarray) -> float:
    """max |R| / (1 - discount (1 - done)) over the rows; inf when a row bootstraps with factor 1."""
    c = np.asarray(discount, np.float64) * (1.0 - np.asarray(done, np.float64))
    r = np.abs(np.asarray(reward, np.float64))
    if r.size == 0:
        return 0.0
    room = 1.0 - c
    if (room <= 0.0).any():
        return math.inf
    return float(np.max(r / room))


def out_of_range(mean_q: Any, bound: Any, margin: float = MARGIN) -> bool:
    """True when |mean_q| exceeds margin x bound (both numbers; a missing one is never out of range)."""
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in (mean_q, bound)):
        return False
    if not (math.isfinite(bound) and bound > 0):
        return False
    return not math.isfinite(mean_q) or abs(mean_q) > margin * bound


class QRangeWatch:
    """Fed every progress row in order; `observe` returns a warning at the first row whose mean Q is out of
    range, a note at the first one back in range, and None otherwise."""

    def __init__(self, margin: float = MARGIN):
        self.margin = margin
        self.outside = False
        self.excursions = 0
        self.largest = 0.0

    def observe(self, row: dict[str, Any]) -> str | None:
        q, bound = row.get("mean_q"), row.get("q_bound")
        if not isinstance(q, int | float) or isinstance(q, bool):
            return None
        if out_of_range(q, bound, self.margin):
            self.largest = max(self.largest, abs(q)) if math.isfinite(q) else math.inf
            if self.outside:
                return None
            self.outside = True
            self.excursions += 1
            return (
                f"mean Q {q:,.4g} at {row.get('env_steps', '?')} env steps is outside the range the rewards "
                f"allow (|Q| <= {bound:,.4g}, x{self.margin:g}): the critic is diverging "
                "(docs/experiments.md, issue 33)"
            )
        if self.outside and isinstance(bound, int | float) and math.isfinite(q):
            self.outside = False
            return f"mean Q {q:,.4g} is back within the range the rewards allow (|Q| <= {bound:,.4g})"
        return None
