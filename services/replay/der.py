"""Dynamic Experience Replay on a replay shard (the DER paper, Sec. IV and Fig. 2), top to bottom.

Each shard holds a demo zone beside its agent ring (services/replay/zone.py sizes it). It starts with the
human demos of its replay structure, pinned when replay.protect_human_demos is on. With DER on, the
shard keeps that zone fresh from the success pool (services/pool/), which holds the successful
episodes the actors report:

1. When: `RefreshSchedule` is due every der.refresh_interval agent transitions the shard took and/or
   every der.refresh_interval_s seconds, whichever comes first; an attempt that brought nothing (an
   empty pool before the first success, a pool that is down) is retried after `RETRY_S`, not an
   interval later.
2. Ask: one EpisodeRequest to the pool at a time (`DemoRefresh.start_if_due`); the pool answers with one
   episode drawn from what it holds (services/pool/store.py).
3. Admit: an episode whose provenance the run does not accept is refused (with security on, only
   episodes an authenticated actor sent, issue 8); `admit` raises WireError and the zone is unchanged.
4. Replace: the episode becomes n-step transitions, as the actors' own do (shared/nstep.py), and goes
   whole into the zone's FIFO (`store_pool_episode` -> ReplayShard.add_demo_episode), which evicts the
   oldest unpinned zone rows; those rows enter with the shard's max priority, so the learner sees them.
5. Done: `finish` ends the attempt; the service logs each admitted episode to its write-ahead log, and a
   restore replays them through `store_pool_episode` again.

Pure: numpy and the shard; the service (services/replay/service.py) does the Zenoh query and calls these.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from shared.nstep import nstep_episode
from shared.protocol.messages import EpisodeRecord
from shared.protocol.stamps import episode_stamps, sender_key
from shared.protocol.transitions import SOURCE_POOL
from shared.protocol.wire import WireError
from shared.security.session import required_provenance

if TYPE_CHECKING:
    from services.replay.buffer import ReplayShard
    from shared.config import RunConfig


class RefreshSchedule:
    """When a shard should pull a pool episode: every interval_transitions inserted and/or interval_s seconds.

    Due as soon as either set interval has elapsed since the last mark (or since start_inserted/start_s);
    pass start_s=time.monotonic() at start, else the time interval counts from 0. `retry` makes it due
    again after a short delay, for an attempt that brought nothing (an empty pool before the first success):
    without it a shard could wait a whole interval after the pool's first episode.
    """

    def __init__(
        self,
        interval_transitions: int | None = None,
        interval_s: float | None = None,
        *,
        start_inserted: int = 0,
        start_s: float = 0.0,
    ) -> None:
        if interval_transitions is None and interval_s is None:
            raise ValueError("RefreshSchedule needs interval_transitions or interval_s (or both)")
        if interval_transitions is not None:
            if isinstance(interval_transitions, bool) or not isinstance(
                interval_transitions, int | np.integer
            ):
                raise ValueError(f"interval_transitions must be an int, got {interval_transitions!r}")
            if interval_transitions < 1:
                raise ValueError(f"interval_transitions must be >= 1, got {interval_transitions}")
        if interval_s is not None and not (np.isfinite(interval_s) and interval_s > 0):
            raise ValueError(f"interval_s must be finite and > 0, got {interval_s!r}")
        self.interval_transitions = interval_transitions
        self.interval_s = interval_s
        self.last_inserted = int(start_inserted)
        self.last_s = float(start_s)
        self.retry_at: float | None = None

    def due(self, inserted_total: int, now_s: float) -> bool:
        """True when a refresh should happen now."""
        by_count = (
            self.interval_transitions is not None
            and inserted_total - self.last_inserted >= self.interval_transitions
        )
        by_time = self.interval_s is not None and now_s - self.last_s >= self.interval_s
        by_retry = self.retry_at is not None and now_s >= self.retry_at
        return by_count or by_time or by_retry

    def mark(self, inserted_total: int, now_s: float) -> None:
        """Record that a refresh happened (or was attempted) at this point."""
        self.last_inserted = int(inserted_total)
        self.last_s = float(now_s)
        self.retry_at = None

    def retry(self, now_s: float, delay_s: float) -> None:
        """The last attempt brought nothing: be due again `delay_s` after `now_s` (or earlier by interval)."""
        if not (np.isfinite(delay_s) and delay_s > 0):
            raise ValueError(f"delay_s must be finite and > 0, got {delay_s!r}")
        self.retry_at = float(now_s) + float(delay_s)


class DemoRefresh:
    """One shard's DER refresh: when to ask the pool, and what to do with its answer."""

    RETRY_S = 1.0  # an attempt that brought no episode is retried this soon

    def __init__(self, cfg: RunConfig, shard: ReplayShard, start_s: float) -> None:
        self.shard = shard
        self.n_step, self.gamma = cfg.actor.n_step, cfg.actor.gamma
        self.schedule = RefreshSchedule(cfg.der.refresh_interval, cfg.der.refresh_interval_s, start_s=start_s)
        self.required_provenance = required_provenance(cfg.bus)  # of pool episodes (issue 8)
        self.in_flight = False
        self.got = 0  # episodes admitted in the attempt in flight

    def start_if_due(self, now_s: float) -> bool:
        """True when the service should send one EpisodeRequest now (none is in flight and one is due)."""
        inserted = self.shard.inserted["agent"]
        if self.in_flight or not self.schedule.due(inserted, now_s):
            return False
        self.schedule.mark(inserted, now_s)
        self.in_flight, self.got = True, 0
        return True

    def admit(self, msg: EpisodeRecord) -> None:
        """A pool episode into the zone; raises WireError (zone unchanged) for one this run refuses."""
        need = self.required_provenance
        if need is not None and msg.provenance != need:
            raise WireError(
                "episode.provenance",
                f"{msg.provenance or 'unset'!r}: this run admits only pool episodes an authenticated "
                f"actor sent ({need!r})",
            )
        store_pool_episode(self.shard, msg, self.n_step, self.gamma)
        self.got += 1

    def finish(self, now_s: float) -> None:
        """The attempt's replies are all in; with none admitted, ask again RETRY_S from now."""
        self.in_flight = False
        if self.got == 0:
            self.schedule.retry(now_s, self.RETRY_S)


def store_pool_episode(shard: ReplayShard, msg: EpisodeRecord, n_step: int, gamma: float) -> None:
    """A pool episode as n-step transitions into the shard's zone FIFO (also what a restore replays)."""
    cols = nstep_episode(msg.obs, msg.action, msg.reward, msg.terminated, n_step, gamma)
    stamps = None
    if shard.stamps is not None:  # debug.integrity: the pool episode's rows checked like any
        rows = int(cols["reward"].shape[0])
        stamps = episode_stamps(sender_key(msg.sender, msg.incarnation), msg.episode_id, 0, rows)
    shard.add_demo_episode(cols, source=SOURCE_POOL, stamps=stamps)
