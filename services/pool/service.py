"""Success pool service: receives whole successful episodes (acknowledged), serves random ones."""

from __future__ import annotations

from typing import Any

from services.pool.store import EpisodeStore
from shared.bus import Dedup, blocking_publisher
from shared.messages import Ack, Empty, EpisodeRecord, EpisodeRequest, Message, peek_sender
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
        self._ack_pubs: dict[str, Any] = {}

    def setup(self) -> None:
        self.subscribe(self.keys.pool_episodes, "episode")
        self.queryable(self.keys.pool_sample, "sample")

    def _ack(self, sender: str, accepted: list[int], rejected: list[tuple[int, str]]) -> None:
        pub = self._ack_pubs.get(sender)
        if pub is None:
            pub = self._ack_pubs[sender] = self.declare(
                blocking_publisher(self.session, self.keys.ack(sender))
            )
        pub.put(Ack(receiver=f"pool/{self.instance}", accepted=accepted, rejected=rejected).encode())

    def on_episode(self, payload: bytes) -> None:
        try:
            ep = self.decode(payload, EpisodeRecord)
        except WireError as e:
            # Answer a rejection when the sender can still be read, so it does not resend forever.
            sender, seq = peek_sender(payload)
            if sender is not None:
                self._ack(sender, [], [(seq, str(e))])
            raise
        if not ep.success:
            # Checked before de-duplication: a resent unsuccessful episode is refused again, never acked.
            self._ack(ep.sender, [], [(ep.seq, "episode.success: only successful episodes enter the pool")])
            self.counters["rejected.unsuccessful"] += 1
            return
        steps = int(ep.reward.shape[0])
        if steps > self.store.capacity_transitions:
            # Refused before de-duplication, so a resend is not acked as a stored duplicate.
            err = WireError("episode.reward", f"{steps} steps exceed pool.capacity_transitions")
            self._ack(ep.sender, [], [(ep.seq, str(err))])
            raise err
        if not self.dedup.seen(ep.sender, ep.seq):
            self.store.add(payload, steps)
            self.counters["episodes_received"] += 1
        else:
            self.counters["duplicates"] += 1
        self._ack(ep.sender, [ep.seq], [])

    def on_sample(self, payload: bytes, query: Any) -> Message | bytes:
        self.decode(payload, EpisodeRequest)
        stored = self.store.sample()
        self.counters["samples_served"] += 1
        # Episodes are stored as their validated wire bytes: replying needs no re-encoding.
        return Empty(reason="pool is empty") if stored is None else stored

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), **self.store.stats()}
