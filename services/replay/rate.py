"""Samples-per-insert rate control of one shard (Reverb's SampleToInsertRatio, with an error buffer); pure.

Keeps `spi * (inserted - min_size) - sampled` within [-tolerance, +tolerance]: an insert that would push
it above is deferred (the actor is told to resend later, so it slows down), a sample that would push it
below is refused for now (the learner waits a little). Before `min_size` agent transitions are in the
shard, inserts are never held back and samples are left to the learner's own `learning_starts`.

Never deadlocked: with tolerance >= batch + spi * fragment (checked at construction for the run's sizes),
whenever an insert of a fragment is refused a sample of a batch is allowed, and the other way round.

Nor across shards at the start. `min_size` is the shard's part of learning_starts (learning_starts /
shards), but the actors pick shards at random and the learner starts on the sum over shards: a shard
that got more than its part could otherwise defer inserts at min_size + tolerance / spi while the sum
was still short of learning_starts, and with every actor's few unacknowledged fragments waiting on it,
no shard grew, the learner never started and nothing moved again (seen in a peg-in-hole run: 1,100 and
700 transitions against learning_starts 2,000). So until the shard's first counted sample, inserts are
held back only once the shard alone holds `start_at` (the run's learning_starts), when the learner has
started whatever the other shards hold. What it took past its part is owed as samples (the ratio is
still counted from min_size), so it then defers until the learner has caught up.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shared.config import RunConfig


class RateLimiter:
    def __init__(self, samples_per_insert: float, tolerance: float, min_size: int, batch: int, fragment: int,
                 start_at: int | None = None):  # fmt: skip
        if not (np.isfinite(samples_per_insert) and samples_per_insert > 0):
            raise ValueError(f"samples_per_insert must be finite and > 0, got {samples_per_insert!r}")
        need = batch + samples_per_insert * fragment
        if not (np.isfinite(tolerance) and tolerance >= need):
            raise ValueError(
                f"rate tolerance {tolerance!r} must be >= train_batch_size + samples_per_insert * "
                f"sample_batch_size = {need:g}, or inserts and samples could both wait for each other"
            )
        if min_size < 0:
            raise ValueError(f"min_size must be >= 0, got {min_size}")
        start_at = min_size if start_at is None else start_at
        if start_at < min_size:
            raise ValueError(f"start_at (learning_starts) {start_at} must be >= min_size {min_size}")
        self.spi = float(samples_per_insert)
        self.tolerance = float(tolerance)
        self.min_size = int(min_size)
        self.start_at = int(start_at)
        self.inserted = 0
        self.sampled = 0
        self.deferred_inserts = 0
        self.refused_samples = 0

    def _diff(self, inserted: int, sampled: int) -> float:
        return self.spi * (inserted - self.min_size) - sampled

    def can_insert(self, n: int) -> bool:
        if self.inserted + n <= self.min_size:
            return True
        if self.sampled == 0 and self.inserted < self.start_at:
            return True  # the learner may not have started: see the module's docstring
        return self._diff(self.inserted + n, self.sampled) <= self.tolerance

    def can_sample(self, n: int) -> bool:
        if self.inserted < self.min_size:
            return True  # still filling: the learner's learning_starts decides
        return self._diff(self.inserted, self.sampled + n) >= -self.tolerance

    def try_insert(self, n: int) -> bool:
        """Count an insert of n transitions if allowed now; False (counted) when it must wait."""
        if not self.can_insert(n):
            self.deferred_inserts += 1
            return False
        self.inserted += n
        return True

    def try_sample(self, n: int) -> bool:
        """Count a sample of n transitions if allowed now. While the shard is still filling, samples
        (of human demos, say) are allowed and not counted: the ratio is over agent data from min_size."""
        if self.inserted < self.min_size:
            return True
        if not self.can_sample(n):
            self.refused_samples += 1
            return False
        self.sampled += n
        return True

    def stats(self) -> dict[str, float]:
        return {
            "samples_per_insert_target": self.spi,
            "samples_per_insert": round(self.sampled / max(self.inserted - self.min_size, 1), 4),
            "min_size": self.min_size,
            "start_at": self.start_at,
            "inserted": self.inserted,
            "sampled": self.sampled,
            "deferred_inserts": self.deferred_inserts,
            "refused_samples": self.refused_samples,
        }

    def state(self) -> dict[str, int]:
        return {"inserted": self.inserted, "sampled": self.sampled, "deferred_inserts": self.deferred_inserts,
                "refused_samples": self.refused_samples}  # fmt: skip

    def load_state(self, state: dict[str, int]) -> None:
        for k in ("inserted", "sampled", "deferred_inserts", "refused_samples"):
            setattr(self, k, int(state[k]))


def rate_limiter(cfg: RunConfig) -> RateLimiter | None:
    """The shard's samples-per-insert limiter (replay.samples_per_insert or learner.replay_ratio), or None
    when it is off."""
    r, spi = cfg.replay, cfg.samples_per_insert
    if spi is None:
        return None
    batch, frag = cfg.learner.train_batch_size, cfg.actor.sample_batch_size
    tolerance = r.rate_tolerance if r.rate_tolerance is not None else 2 * (batch + spi * frag)
    starts = cfg.learner.learning_starts
    return RateLimiter(spi, tolerance, starts // r.num_shards, batch, frag, start_at=starts)
