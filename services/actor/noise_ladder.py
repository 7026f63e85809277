"""Ape-X's exploration schedule over every worker of the run, however many actors they belong to.

Ape-X gives worker i of N the noise scale base * 0.4 ** (1 + 7 i / (N - 1)): positions i / (N - 1)
evenly over [0, 1]. With actors joining and leaving, N is not known when a worker starts, and a ladder
recomputed for each new N would move every worker's noise. So the run's worker g (its global index,
from the learner's worker slots) takes position u(g) of one fixed sequence: 0, 1, then the van der Corput
points 1/2, 1/4, 3/4, 1/8, 5/8, 3/8, 7/8, ... The first N positions are exactly Ape-X's for N = 1, 2, 3, 5,
9, 17, 33, ...; for any other N they are as evenly spread as one more halving allows (30 workers: gaps of
1/32 and 1/16 where Ape-X has 1/29). A worker that joins fills the widest gap; none moves.
"""

from __future__ import annotations


def ladder_position(g: int) -> float:
    """Worker g's position on the ladder: 0, 1, then van der Corput's base-2 points of g - 1."""
    if g < 0:
        raise ValueError(f"global worker index: expected >= 0, got {g}")
    if g < 2:
        return float(g)
    n, u, bit = g - 1, 0.0, 0.5
    while n:
        if n & 1:
            u += bit
        n >>= 1
        bit /= 2
    return u


def ladder_noise_scale(base_scale: float, g: int) -> float:
    """Worker g's noise scale: base * 0.4 ** (1 + 7 u(g)), from base * 0.4 (u = 0) to base * 0.4 ** 8."""
    return float(base_scale) * 0.4 ** (1.0 + 7.0 * ladder_position(g))
