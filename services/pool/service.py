"""Success pool service: receives whole successful episodes (acknowledged), serves random ones."""

from __future__ import annotations

from typing import Any

from services.pool.store import EpisodeStore
from shared.bus import Dedup
from shared.messages import Empty, EpisodeRecord, EpisodeRequest, Message
from shared.service import Service
from shared.wire import WireError


class PoolService(Service):
    role = "pool"

    def __init__(self, cfg: Any, spec: Any, instance: str = "0"):
        super().__init__(cfg, instance, spec)
        self.store = EpisodeStore(
            cfg.pool.capacity_episodes, cfg.pool.capacity_transitions, seed=cfg.seed + 7
        )
        self.dedup = Dedup()

    def setup(self) -> None:
        self.subscribe(self.keys.pool_episodes, "episode")
        self.queryable(self.keys.pool_sample, "sample")

    def on_episode(self, payload: bytes) -> None:
        ep = self.decode_acked(payload, EpisodeRecord)
        if not ep.success:
            # Checked before de-duplication: a resent unsuccessful episode is refused again, never acked.
            self.ack(
                ep.sender,
                ep.incarnation,
                [],
                [(ep.seq, "episode.success: only successful episodes enter the pool")],
            )
            self.counters["rejected.unsuccessful"] += 1
            return
        steps = int(ep.reward.shape[0])
        if steps > self.store.capacity_transitions:
            # Refused before de-duplication, so a resend is not acked as a stored duplicate.
            err = WireError("episode.reward", f"{steps} steps exceed pool.capacity_transitions")
            self.ack(ep.sender, ep.incarnation, [], [(ep.seq, str(err))])
            raise err
        if not self.dedup.seen(ep.sender, ep.incarnation, ep.seq):
            self.store.add(payload, steps)
            self.counters["episodes_received"] += 1
        else:
            self.counters["duplicates"] += 1
        self.ack(ep.sender, ep.incarnation, [ep.seq], [])

    def on_sample(self, payload: bytes, query: Any) -> Message | bytes:
        self.decode(payload, EpisodeRequest)
        stored = self.store.sample()
        self.counters["samples_served"] += 1
        # Episodes are stored as their validated wire bytes: replying needs no re-encoding.
        return Empty(reason="pool is empty") if stored is None else stored

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), **self.store.stats()}
