"""Which actors' EpisodeMetrics count toward the success rate, the stop rule and the normaliser.

Only workers seen holding a worker liveliness token during the run count (issue 8, part 4). With TLS and
access control on, only an actor certificate may declare one, so the stop rule is met only by metrics
from authenticated actors. A token and the first metrics after it travel separately: metrics of a worker
not yet known are held for its grace (at most `max_held` of them) and counted once its token arrives, or
refused once the grace is over. Pure: fed by the learner's thread, no Zenoh.
"""

from __future__ import annotations

import collections
from typing import Literal

from shared.bus.members import KnownMembers, Probation, plausible_instance
from shared.protocol.messages import EpisodeMetrics

MEMBER_GRACE_S = 2.0
MAX_HELD_METRICS = 1000

Verdict = Literal["count", "held", "refused"]


def worker_id(m: EpisodeMetrics) -> str:
    """The id a worker's token carries (services/actor/worker.py: sender id)."""
    return f"{m.actor_id}.w{m.worker}"


class MetricsGate:
    def __init__(
        self, workers: KnownMembers, grace_s: float = MEMBER_GRACE_S, max_held: int = MAX_HELD_METRICS
    ):
        self.workers = workers
        self.max_held = max_held
        self._probation = Probation(grace_s)
        self._held: collections.deque[tuple[str, EpisodeMetrics]] = collections.deque()

    def offer(self, m: EpisodeMetrics, now: float) -> Verdict:
        """Count it now, hold it for its worker's token, or refuse it (an id no token can carry, the grace
        over, or too many held)."""
        worker = worker_id(m)
        if worker in self.workers:
            return "count"
        if (
            plausible_instance(worker)
            and len(self._held) < self.max_held
            and self._probation.waiting(worker, now)
        ):
            self._held.append((worker, m))
            return "held"
        return "refused"

    def due(self, now: float) -> tuple[list[EpisodeMetrics], list[str]]:
        """Held metrics whose worker is now known (to count), and the workers whose grace ran out (their
        metrics dropped, one id per refused message)."""
        ready: list[EpisodeMetrics] = []
        refused: list[str] = []
        for _ in range(len(self._held)):
            worker, m = self._held.popleft()
            if worker in self.workers:
                self._probation.forget(worker)
                ready.append(m)
            elif self._probation.waiting(worker, now):
                self._held.append((worker, m))
            else:
                refused.append(worker)
        return ready, refused

    def __len__(self) -> int:
        return len(self._held)
