"""Success pool service: receives whole successful episodes (acknowledged), serves random ones.

Only actor workers send episodes here (human demos reach the shards from files, never the pool), so an
episode counts only from a sender ever seen holding a worker liveliness token in this run; another's is
deferred for MEMBER_GRACE_S (its token may still be on its way) and then rejected (issue 8, part 4).
"""

from __future__ import annotations

import time
from typing import Any

from services.pool.store import EpisodeStore
from shared.bus.delivery import Dedup
from shared.bus.members import KnownMembers, Probation, watch_members
from shared.protocol.messages import Empty, EpisodeRecord, EpisodeRequest, Message
from shared.protocol.wire import WireError
from shared.security.session import provenance
from shared.service.durable import Durability, DurableService
from shared.service.persist import iter_records

WAL_EPISODE = b"E"
# An episode of a sender not (yet) seen holding a worker token is deferred until this long after its first
# such episode (and a little more: its resend comes once the grace is over), then rejected. A deferred
# episode is resent once; a deferred resend spends none of its sender's actor.max_attempts.
MEMBER_GRACE_S = 2.0
MEMBER_MARGIN_MS = 100


class PoolService(DurableService):
    role = "pool"
    DISK_RETRY_MS = 1000  # an episode the WAL could not take (a full disk) is resent after this long

    def __init__(self, cfg: Any, spec: Any, instance: str = "0", restore: bool = False):
        super().__init__(cfg, instance, spec)
        self.store = EpisodeStore(
            cfg.pool.capacity_episodes, cfg.pool.capacity_transitions, seed=cfg.seed + 7,
            capacity_bytes=cfg.pool.capacity_bytes,
        )  # fmt: skip
        self.dedup = Dedup()
        self.provenance = provenance(cfg.bus)  # stamped on every episode it admits
        self.workers = KnownMembers(self.keys, "worker")  # fed from setup() on
        self._probation = Probation(MEMBER_GRACE_S)
        self.durable = (
            Durability(cfg, f"pool-{instance}", self._snapshot, self.log) if cfg.persist.enabled else None
        )
        restored = self.durable.start(restore) if self.durable is not None else None
        if restored is not None:
            self._restore(restored)

    def tick(self) -> bool:
        return self.durable_tick()

    def setup(self) -> None:
        self.declare(watch_members(self.session, self.keys, self.workers))  # before the episodes arrive
        self.subscribe(self.keys.pool_episodes, "episode", self.on_episode)
        self.queryable(self.keys.pool_sample, "sample", self.on_sample)
        self.queryable(self.keys.checkpoint(self.role, self.instance), "checkpoint", self.on_checkpoint)

    # ---- durability --------------------------------------------------------------------------------
    def _snapshot(self) -> tuple[dict[str, Any], dict[str, Any]]:
        meta, arrays = self.store.state_dict()
        state = {
            "service": "pool", "run_id": self.cfg.run_id, "instance": self.instance, "store": meta,
            "dedup": self.dedup.state(), "counters": dict(self.counters),
        }  # fmt: skip
        return state, {f"store.{k}": v for k, v in arrays.items()}

    def _restore(self, r: Any) -> None:
        if r.meta is not None:
            if r.meta.get("service") != "pool":
                raise ValueError(f"checkpoint of {r.meta.get('service')}, not of the pool")
            self.store.load_state_dict(
                r.meta["store"], {k[6:]: v for k, v in r.arrays.items() if k.startswith("store.")}
            )
            self.dedup = Dedup.from_state(r.meta["dedup"])
            self.counters.update(r.meta["counters"])
        eps = bad = 0
        for tag, payload in iter_records(r.records()):
            try:
                if tag != WAL_EPISODE:
                    raise WireError("wal.tag", f"unknown record tag {tag!r}")
                ep = self.decode(payload, EpisodeRecord)
                if not self.dedup.seen(ep.sender, ep.incarnation, ep.seq):
                    self.store.add(payload, int(ep.reward.shape[0]))
                    self.counters["episodes_received"] += 1
                    eps += 1
            except (WireError, ValueError) as e:
                bad += 1
                self.log.error("restore: skipped a WAL record: %s", e)
        self.durable.restored.update(r.summary())  # the WAL counts are known now
        self.durable.restored.update(wal_episodes=eps, wal_bad_records=bad, episodes=len(self.store))
        self.log.info("restored: %s", self.durable.restored)

    # ---- episodes ----------------------------------------------------------------------------------
    def on_episode(self, payload: bytes) -> None:
        ep = self.decode_acked(payload, EpisodeRecord)
        if not self._from_a_worker(ep):
            return
        if not ep.success:
            # Checked before de-duplication: a resent unsuccessful episode is refused again, never acked.
            reason = "episode.success: only successful episodes enter the pool"
            self.ack(ep.sender, ep.incarnation, [], [(ep.seq, reason)])
            self.counters["rejected.unsuccessful"] += 1
            return
        steps = int(ep.reward.shape[0])
        for field, size, limit in (
            ("episode.reward", steps, self.store.capacity_transitions),
            ("episode", len(payload), self.store.capacity_bytes),
        ):
            if size > limit:
                # Refused before de-duplication, so a resend is not acked as a stored duplicate.
                what = (
                    "steps exceed pool.capacity_transitions"
                    if field == "episode.reward"
                    else "bytes exceed pool.capacity_bytes"
                )
                err = WireError(field, f"{size} {what} ({limit})")
                self.ack(ep.sender, ep.incarnation, [], [(ep.seq, str(err))])
                raise err
        if not self.dedup.contains(ep.sender, ep.incarnation, ep.seq):
            if ep.provenance != self.provenance:  # the pool's word, never the sender's
                payload = ep.model_copy(update={"provenance": self.provenance}).encode()
            # Logged first, then stored and marked seen, then acked: an episode the WAL could not take
            # (a full disk) is neither stored nor marked, and its sender resends it after DISK_RETRY_MS.
            if self.durable is not None and not self.durable.log_record(WAL_EPISODE, payload):
                self.counters["inserts_deferred_disk"] += 1
                self.ack(
                    ep.sender, ep.incarnation, [], [], deferred=[ep.seq], retry_after_ms=self.DISK_RETRY_MS
                )
                return
            self.store.add(payload, steps)
            self.dedup.seen(ep.sender, ep.incarnation, ep.seq)
            self.counters["episodes_received"] += 1
        else:
            self.counters["duplicates"] += 1
        self.ack(ep.sender, ep.incarnation, [ep.seq], [])

    def _from_a_worker(self, ep: EpisodeRecord) -> bool:
        """True when the episode's sender has been seen holding a worker token in this run; otherwise it is
        deferred until the sender's grace is over and rejected after it (counted either way)."""
        if ep.sender in self.workers:
            self._probation.forget(ep.sender)
            return True
        left = self._probation.left(ep.sender, time.monotonic())
        if left > 0.0:
            retry_ms = int(left * 1000) + MEMBER_MARGIN_MS
            self.ack(ep.sender, ep.incarnation, [], [], deferred=[ep.seq], retry_after_ms=retry_ms)
            self.counters["deferred.not_an_actor"] += 1
            return False
        # Before de-duplication: a resend is refused again, never acked as a stored duplicate.
        err = WireError("episode.sender", f"{ep.sender!r} never held a worker liveliness token in this run")
        self.ack(ep.sender, ep.incarnation, [], [(ep.seq, str(err))])
        self.reject("not_an_actor", err)
        return False

    def on_sample(self, payload: bytes, query: Any) -> Message | bytes:
        self.decode(payload, EpisodeRequest)
        stored = self.store.sample()
        self.counters["samples_served"] += 1
        # Episodes are stored as their validated wire bytes: replying needs no re-encoding.
        return Empty(reason="pool is empty") if stored is None else stored

    def stats(self) -> dict[str, Any]:
        data = {**super().stats(), **self.store.stats()}
        data["senders"] = {f"{k[0]}/{k[1]}": n for k, n in self.dedup.stored.items()}
        data["workers"] = self.workers.stats()
        data["provenance"] = self.provenance
        if self.durable is not None:
            data["persist"] = self.durable.stats()
        return data
