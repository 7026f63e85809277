"""Which weights reply a worker takes: it follows one learner incarnation at a time (issue 8, part 4).

"The highest version wins" let a peer that answered the weights query once with version 2^62-1 lock
every worker out of the real learner's weights for good. A learner's versions only grow within one
incarnation (one process life; a resumed learner is a new one), so a worker compares versions only
within the incarnation it follows and changes incarnation only when that one has gone quiet:

- within the followed incarnation, a `Weights` of a version above the one held is taken; one of a
  version at or below it is stale (`rejected.weights_stale`). A real learner never sends its follower
  stale weights: it answers `NotModified` when the follower already holds its latest version.
- a sync hears from the followed incarnation when it takes newer weights from it, or gets its
  `NotModified` for the version held. Stale weights are no sign of life: a peer replaying the same
  reply is not a learner answering.
- after `patience` syncs in a row (this one included) without hearing from it, or when none is
  followed yet, the worker takes a `Weights` of another incarnation, which becomes the followed one
  with its version as the new floor (`weights_incarnation_switches` counts the changes). Among several,
  the lowest version (then the smallest incarnation) is taken: der's versions count up from 1, and a
  huge one is what an attacker sends.

So a peer that answers once with a huge version under a made-up incarnation and then goes quiet, or
keeps sending that reply beside the real learner, holds a worker for at most `patience` syncs; and a
resumed learner (a new incarnation, possibly a lower version) is followed at most `patience` syncs
after the old one stopped answering. A peer that mimics a learner's answers (newer versions, or
`NotModified` for whatever the worker holds) is not stopped here: that needs authenticated peers.

Pure: no Zenoh, no torch; the worker (worker.py) validates each reply whole before offering it.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

PATIENCE = 3  # syncs without a word from the followed incarnation before another may be followed


@dataclass(frozen=True)
class Offer:
    """One valid reply of a weights sync: `full` for Weights (which can be taken), else NotModified."""

    incarnation: str
    version: int
    full: bool = True


class WeightsFollower:
    """The followed learner incarnation and the version held of it; `sync` decides each weights sync."""

    def __init__(self, patience: int = PATIENCE):
        if patience < 1:
            raise ValueError(f"patience {patience} must be >= 1")
        self.patience = patience
        self.incarnation: str | None = None  # followed; None until a first Weights is taken
        self.version = -1  # the version held of it (-1: none)
        self.quiet = 0  # syncs in a row without hearing from the followed incarnation
        self.counters: Counter[str] = Counter()

    def request(self) -> tuple[str, int]:
        """(have_incarnation, have_version) for the WeightsRequest: what is held."""
        return self.incarnation or "", self.version

    def _slot(self, o: Offer) -> str | None:
        """Which of the two Weights a sync can take `o` may be: "followed" (of the followed incarnation,
        above the version held) or "other" (of another incarnation); None: it can never be taken."""
        if not o.full:
            return None
        if o.incarnation != self.incarnation:
            return "other"
        return "followed" if o.version > self.version else None

    @staticmethod
    def _better(slot: str, a: Offer, b: Offer | None) -> bool:
        """`a` beats `b` in its slot: the newest of the followed incarnation, the lowest (version,
        incarnation) of the others (the first of equals stays)."""
        if b is None:
            return True
        if slot == "followed":
            return a.version > b.version
        return (a.version, a.incarnation) < (b.version, b.incarnation)

    def keep(self, offer: Offer, kept: dict[str, Offer]) -> str | None:
        """Update `kept` (slot -> offer) with `offer`; the slot it now fills, else None. Whatever `sync`
        takes of a set of offers is what `keep` kept of them, so a caller need hold on to only those
        (at most two) replies' contents, however many replies came."""
        slot = self._slot(offer)
        if slot is None or not self._better(slot, offer, kept.get(slot)):
            return None
        kept[slot] = offer
        return slot

    def sync(self, offers: list[Offer]) -> Offer | None:
        """The replies of one sync (valid ones, in arrival order) -> the Weights to take, or None. The
        state moves as though the returned offer is taken: validate before offering, never after."""
        followed = self.incarnation
        kept: dict[str, Offer] = {}
        heard = False
        for o in offers:
            self.keep(o, kept)
            if o.incarnation == followed:
                if not o.full:
                    heard = heard or o.version == self.version
                elif o.version <= self.version:
                    self.counters["rejected.weights_stale"] += 1
        if followed is not None:
            newest = kept.get("followed")
            if newest is not None:
                self.version, self.quiet = newest.version, 0
                return newest
            if heard:
                self.quiet = 0
                return None
            self.quiet += 1
            if self.quiet < self.patience:
                return None
        best = kept.get("other")
        if best is None:
            return None
        if followed is not None:
            self.counters["weights_incarnation_switches"] += 1
        self.incarnation, self.version, self.quiet = best.incarnation, best.version, 0
        return best


__all__ = ["PATIENCE", "Offer", "WeightsFollower"]
