"""Replay shard service: acknowledged inserts, prioritized sampling, priority updates, DER refresh."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zenoh

from services.replay.buffer import ReplayShard, warm_up
from services.replay.der import DemoRefresh, store_pool_episode
from services.replay.ingest import DATA, OK, PLAIN, ROWS, SEQ, FragmentParser
from services.replay.rate import rate_limiter
from services.replay.zone import demos_for_shard
from shared.bus.delivery import Dedup
from shared.bus.inbox import reply_handler
from shared.bus.session import payload_bytes
from shared.config import RunConfig
from shared.nstep import nstep_episode
from shared.protocol.fast_codecs import decode_fragment
from shared.protocol.messages import (
    Empty,
    EpisodeRecord,
    EpisodeRequest,
    ExperienceFragment,
    Message,
    PriorityUpdate,
    RunSpec,
    SampleBatch,
    SampleRequest,
)
from shared.protocol.wire import WireError
from shared.service.durable import Durability, DurableService
from shared.service.persist import iter_records
from shared.spec import human_demos

WAL_FRAGMENT, WAL_EPISODE = b"F", b"E"


class ReplayService(DurableService):
    role = "replay"

    def __init__(self, cfg: RunConfig, spec: RunSpec, shard_id: int, restore: bool = False):
        super().__init__(cfg, str(shard_id), spec)
        if not 0 <= shard_id < cfg.replay.num_shards:
            raise ValueError(f"shard id {shard_id} not in 0..{cfg.replay.num_shards - 1} (replay.num_shards)")
        self.shard_id = shard_id
        # Before the token: an empty numba cache would otherwise stall the first inserts for seconds.
        self.log.info("compiled replay paths ready in %.2f s", warm_up())
        self.shard = ReplayShard.for_run(cfg, spec.obs_dim, spec.act_dim, shard_id)
        self.dedup = Dedup()
        self.parser = FragmentParser(spec, cfg.bus.max_payload_bytes)
        self._priority_sub_key = self.keys.shard_priorities(shard_id)
        self.refresh = DemoRefresh(cfg, self.shard, time.monotonic()) if cfg.der.enabled else None
        self._prefetched: tuple[int, bytes] | None = None  # (batch size, an encoded SampleBatch)
        self._want_batch = 0  # the batch size last asked for (replay.prefetch)
        self._pending_updates: list[bytes] = []  # priority updates received, not yet applied
        self.rate = rate_limiter(cfg)
        self.durable = (
            Durability(cfg, f"replay-{shard_id}", self._snapshot, self.log) if cfg.persist.enabled else None
        )
        restored = self.durable.start(restore) if self.durable is not None else None
        if restored is None:
            self.demo_ids = self._preload_demos()
        else:
            self._restore(restored)
        st = self.shard.stats()
        self.log.info("demo zone %d slots (%d human demo transitions), agent ring %d, DER %s",
                      st["zone_capacity"], st["zone_by_source"]["human_demo"], st["agent_capacity"],
                      "on" if cfg.der.enabled else "off")  # fmt: skip

    # ---- durability --------------------------------------------------------------------------------
    def _snapshot(self) -> tuple[dict[str, Any], dict[str, Any]]:
        self.apply_pending_priorities()
        meta, arrays = self.shard.state_dict()
        state = {
            "service": "replay", "run_id": self.cfg.run_id, "shard_id": self.shard_id, "shard": meta,
            "dedup": self.dedup.state(), "demo_ids": list(self.demo_ids), "counters": dict(self.counters),
            "rate": self.rate.state() if self.rate is not None else None,
        }  # fmt: skip
        return state, {f"shard.{k}": v for k, v in arrays.items()}

    def _restore(self, r: Any) -> None:
        """The newest good checkpoint, then every WAL record after it, through the insert paths."""
        if r.meta is not None:
            if r.meta.get("service") != "replay" or r.meta.get("shard_id") != self.shard_id:
                raise ValueError(
                    f"checkpoint of {r.meta.get('service')} {r.meta.get('shard_id')}, not this shard"
                )
            self.shard.load_state_dict(
                r.meta["shard"], {k[6:]: v for k, v in r.arrays.items() if k.startswith("shard.")}
            )
            self.dedup = Dedup.from_state(r.meta["dedup"])
            self.demo_ids = list(r.meta["demo_ids"])
            self.counters.update(r.meta["counters"])
            if self.rate is not None and r.meta.get("rate"):
                self.rate.load_state(r.meta["rate"])
        else:
            self.demo_ids = self._preload_demos()
        frags = rows = eps = bad = 0  # what the WAL added
        for tag, payload in iter_records(r.records()):
            try:
                if tag == WAL_FRAGMENT:
                    frag = self.decode(payload, ExperienceFragment)
                    if self._store_fragment(frag):
                        frags += 1
                        rows += int(frag.columns["reward"].shape[0])
                        if self.rate is not None:
                            self.rate.inserted += int(frag.columns["reward"].shape[0])
                elif tag == WAL_EPISODE:
                    self._store_episode(self.decode(payload, EpisodeRecord))
                    eps += 1
                else:
                    raise WireError("wal.tag", f"unknown record tag {tag!r}")
            except (WireError, ValueError) as e:
                bad += 1
                self.log.error("restore: skipped a WAL record: %s", e)
        self.counters["fragments_inserted"] += frags
        self.counters["refreshes"] += eps
        st = self.shard.stats()
        self.durable.restored.update(r.summary())  # the WAL counts are known now
        self.durable.restored.update(
            wal_fragments=frags, wal_fragment_rows=rows, wal_episodes=eps, wal_bad_records=bad,
            size=st["size"], agent_size=st["agent_size"], inserted_agent=st["inserted"]["agent"],
            zone_by_source=st["zone_by_source"], priority_sum=self.shard.priority_sum(),
        )  # fmt: skip
        self.log.info("restored: %s", self.durable.restored)

    def _preload_demos(self) -> list[int]:
        r = self.cfg.replay
        if r.structure == "none":
            return []
        episodes = human_demos(self.cfg)
        ids = demos_for_shard(r.structure, self.shard_id, r.num_shards, len(episodes))
        a = self.cfg.actor
        cols = [
            nstep_episode(e["obs"], e["action"], e["reward"], e["terminated"], a.n_step, a.gamma)
            for e in (episodes[i] for i in ids)
        ]
        try:
            self.shard.load_human_demos(cols)
        except ValueError as e:  # refused whole, never some demos dropped quietly
            raise ValueError(f"shard {self.shard_id} cannot preload its human demos {ids}: {e}") from None
        self.log.info("preloaded human demos %s (%s)", ids, r.structure)
        return ids

    def setup(self) -> None:
        self.subscribe(
            self.keys.shard_insert(self.shard_id), "insert", self.on_insert, batch=self.on_insert_batch
        )
        self.subscribe(self._priority_sub_key, "priorities", self.on_priorities)
        self.queryable(self.keys.shard_sample(self.shard_id), "sample", self.on_sample)
        self.queryable(self.keys.checkpoint(self.role, self.instance), "checkpoint", self.on_checkpoint)
        self.handles("pool_reply", self.on_pool_reply)  # the DER refresh's query (reply_handler)
        self.handles("pool_done", self.on_pool_done)

    # ---- inserts (acknowledged) --------------------------------------------------------------------
    RATE_RETRY_MS = 50  # a deferred insert is resent after this long
    DISK_RETRY_MS = 1000  # ... and one the WAL could not take (a full disk) after this long

    def on_insert(self, payload: bytes) -> None:
        self.on_insert_batch([payload])

    def on_insert_batch(self, payloads: list[bytes]) -> None:
        """A burst of fragments: each decoded and de-duplicated; then those new stored in one write,
        recorded as seen, logged in one WAL write, and acked, one ack per sender incarnation (never an
        ack before its fragment is stored and logged).

        The burst is read by one compiled pass (services/replay/ingest.py); a payload it cannot judge
        goes through decode_fragment, which accepts it or names what is wrong."""
        acks: dict[tuple[str, str], tuple[list[int], list[int]]] = {}
        new: list[tuple[tuple[str, str], int, int, int, bytes]] = []  # key, seq, data offset, rows, payload
        slow: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}  # (rows, stamps) decode_fragment read
        burst: set[tuple[str, str, int]] = set()  # a fragment resent within this very burst
        dedup, rate, counters, parser = self.dedup, self.rate, self.counters, self.parser
        counters["insert_bursts"] += 1  # fragments_inserted / insert_bursts: how many a pass takes
        buf, info = parser.parse(payloads)
        try:
            for payload, row in zip(payloads, info, strict=True):
                if row[OK] == PLAIN:
                    sender, inc = parser.ids(buf, row)
                    seq, nrows, rows = row[SEQ], row[ROWS], None
                else:
                    counters["fragments_decoded_slowly"] += 1  # not the workers' form, or refused
                    try:
                        sender, inc, seq, rows, stamps = decode_fragment(payload, self.spec, parser.max_bytes)
                    except WireError as e:
                        self.reject_acked("insert", payload, e)
                        continue
                    nrows = int(rows.shape[0])
                key = (sender, inc)
                entry = acks.get(key)
                if entry is None:
                    entry = acks[key] = ([], [])
                if dedup.contains(sender, inc, seq) or (sender, inc, seq) in burst:
                    counters["duplicates"] += 1
                    entry[0].append(seq)
                    continue
                if rate is not None and not rate.try_insert(nrows):
                    counters["inserts_deferred"] += 1
                    entry[1].append(seq)
                    continue
                burst.add((sender, inc, seq))
                if rows is not None:
                    slow[len(new)] = (rows, stamps)
                new.append((key, seq, row[DATA], nrows, payload))
                entry[0].append(seq)  # acked only once it is stored and logged (_store_burst)
        finally:  # what was decoded is stored, logged and acked even if a later message broke the handler
            self._store_burst(buf, new, slow, acks)

    def _store_burst(self, buf: np.ndarray, new: list[tuple[tuple[str, str], int, int, int, bytes]],
                     slow: dict[int, tuple[np.ndarray, np.ndarray | None]],
                     acks: dict[tuple[str, str], tuple[list[int], list[int]]]) -> None:  # fmt: skip
        """Log a burst's new fragments, then store them and record them as seen, then ack every sender of
        the burst (nothing is acked when storing fails: the senders resend). When the log write fails (a
        full disk), none of them is stored or marked: they are deferred, and resent after DISK_RETRY_MS."""
        retry_ms = self.RATE_RETRY_MS
        if (
            new
            and self.durable is not None
            and not self.durable.log_records(WAL_FRAGMENT, [f[4] for f in new])
        ):
            self.counters["inserts_deferred_disk"] += len(new)
            if self.rate is not None:  # try_insert counted them: they were not inserted after all
                self.rate.inserted -= sum(f[3] for f in new)
            retry_ms, unlogged = self.DISK_RETRY_MS, {(key, seq) for key, seq, *_ in new}
            for key, (accepted, deferred) in acks.items():
                deferred += [q for q in accepted if (key, q) in unlogged]
                accepted[:] = [q for q in accepted if (key, q) not in unlogged]
            new = []
        if new:
            if not slow:  # every one read by the compiled pass: its rows go from the buffer to the ring
                self.shard.add_from_buffer(buf, [f[2] for f in new], [f[3] for f in new])
            else:
                self.shard.add_rows(
                    [slow[i][0] if i in slow else self.shard.rows_in(buf, off, n)
                     for i, (_, _, off, n, _) in enumerate(new)],
                    [slow[i][1] if i in slow else None for i in range(len(new))],
                )  # fmt: skip
            for (sender, inc), seq, *_ in new:  # stored: a resend is a duplicate from now on
                self.dedup.seen(sender, inc, seq)
            self.counters["fragments_inserted"] += len(new)
        for (sender, inc), (accepted, deferred) in acks.items():
            self.ack(sender, inc, accepted, [], deferred=deferred, retry_after_ms=retry_ms if deferred else 0)

    def _store_fragment(self, frag: ExperienceFragment) -> bool:
        """Store a fragment unless it is a duplicate (the caller logs what it stored before acking)."""
        if self.dedup.seen(frag.sender, frag.incarnation, frag.seq):
            return False
        self.shard.add(frag.columns, checked=True, stamps=frag.stamps)
        return True

    # ---- sampling and priorities -------------------------------------------------------------------
    # With replay.prefetch, a shard does the tree work of the learner's loop while it has nothing else
    # to do (next_item): it applies the priority updates it queued, then samples and encodes the next
    # batch of the size last asked for, so a query is answered with bytes already made. The cost is
    # staleness: a served batch may have been sampled before the previous update's priorities were in.
    MAX_PENDING_UPDATES = 16  # queued priority updates applied at once beyond this, idle or not

    def on_sample(self, payload: bytes, query: zenoh.Query) -> Message | bytes:
        req = self.decode(payload, SampleRequest)
        if self.shard.size == 0:
            return Empty(reason="shard is empty")
        if self.rate is not None and not self.rate.try_sample(req.batch_size):
            self.counters["samples_refused"] += 1
            return Empty(reason="rate limited: samples per insert", retry_after_ms=self.RATE_RETRY_MS)
        self.counters["batches_sampled"] += 1
        ready, self._prefetched = self._prefetched, None
        if self.cfg.replay.prefetch:
            self._want_batch = req.batch_size
            if ready is not None and ready[0] == req.batch_size:
                self.counters["batches_prefetched"] += 1
                return ready[1]
        self.apply_pending_priorities()
        return self._sample_batch(req.batch_size)

    def _sample_batch(self, batch_size: int) -> SampleBatch:
        columns, s = self.shard.sample_packed(batch_size)
        # The shard's own arrays, of the wire's dtypes and shapes: built without validation, and the rows
        # go out as they were taken (one block, no repacking).
        return SampleBatch.trusted(
            shard_id=self.shard_id, indices=s["indices"], uids=s["uids"], weights=s["weights"],
            source=s["source"], columns=columns, stamps=s.get("stamps"),
        )  # fmt: skip

    def on_priorities(self, payload: bytes) -> None:
        if not self.cfg.replay.prefetch:
            self._apply_priorities(payload)
            return
        self._pending_updates.append(payload)  # decoded, checked and applied when idle
        if len(self._pending_updates) >= self.MAX_PENDING_UPDATES:
            self.apply_pending_priorities()

    def _apply_priorities(self, payload: bytes) -> None:
        upd = self.decode(payload, PriorityUpdate)
        if upd.shard_id != self.shard_id:
            raise WireError("priority_update.shard_id", f"{upd.shard_id} sent to shard {self.shard_id}")
        try:
            applied = self.shard.update_priorities(upd.indices, upd.uids, upd.priorities)
        except ValueError as e:
            raise WireError("priority_update", str(e)) from None
        self.counters["priorities_applied"] += applied
        self.counters["priorities_stale"] += len(upd.indices) - applied

    def apply_pending_priorities(self) -> bool:
        """Apply the queued priority updates in arrival order (a bad one is rejected and counted, as it
        would have been on arrival); True when there were any."""
        pending, self._pending_updates = self._pending_updates, []
        for payload in pending:
            try:
                self._apply_priorities(payload)
            except WireError as e:
                self.reject("priorities", e)
        return bool(pending)

    def idle_work(self) -> bool:
        """What a shard does with an empty inbox: queued priorities first, then the next batch; True when
        it did something (the loop then looks at its inbox again before waiting)."""
        if self.apply_pending_priorities():
            return True
        if self._want_batch and self._prefetched is None and self.shard.size > 0:
            self._prefetched = (self._want_batch, self._sample_batch(self._want_batch).encode())
            return True
        return False

    def next_item(self, timeout: float) -> tuple[str, Any] | None:
        item = self.inbox.get(0.0)
        if item is not None or timeout <= 0.0:
            return item
        if self.idle_work():
            return self.inbox.get(0.0)
        return self.inbox.get(timeout)

    # ---- DER refresh from the pool -----------------------------------------------------------------
    def tick(self) -> bool:
        worked = self.durable_tick()
        return self._maybe_refresh() or worked

    def _maybe_refresh(self) -> bool:
        if self.refresh is None or not self.refresh.start_if_due(time.monotonic()):
            return False
        self.session.get(
            self.keys.pool_sample,
            handler=reply_handler(self.inbox, "pool_reply", "pool_done"),
            payload=EpisodeRequest().encode(),
            timeout=5.0,
        )
        self.counters["refresh_requests"] += 1
        return True

    def on_pool_done(self, _: Any) -> None:
        if self.refresh is not None:
            self.refresh.finish(time.monotonic())

    def on_pool_reply(self, reply: Any) -> None:
        msg = self.reply_message(reply, EpisodeRecord, "refresh")
        if msg is None or self.refresh is None:
            return
        try:
            self.refresh.admit(msg)
        except WireError as e:
            self.reject("pool_provenance", e)
            return
        # After: an episode the zone refused is never logged. One the WAL could not take stays in the zone
        # (no one was promised it; a restore gets the zone's next refresh instead) and is counted.
        if self.durable is not None and not self.durable.log_record(WAL_EPISODE, payload_bytes(reply.ok)):
            self.counters["refreshes_unlogged"] += 1
        self.counters["refreshes"] += 1

    def _store_episode(self, msg: EpisodeRecord) -> None:
        a = self.cfg.actor
        store_pool_episode(self.shard, msg, a.n_step, a.gamma)

    def stats(self) -> dict[str, Any]:
        self.apply_pending_priorities()  # what a caller reads is what the tree holds
        data = super().stats()
        data["shard"] = self.shard.stats()
        data["human_demo_ids"] = self.demo_ids
        data["senders"] = {f"{k[0]}/{k[1]}": n for k, n in self.dedup.stored.items()}
        if self.durable is not None:
            data["persist"] = self.durable.stats()
        if self.rate is not None:
            data["rate"] = self.rate.stats()
        return data
