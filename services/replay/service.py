"""Replay shard service: acknowledged inserts, prioritized sampling, priority updates, DER refresh."""

from __future__ import annotations

import time
from typing import Any

import zenoh

from services.actor.rollout import nstep_episode
from services.replay.buffer import RefreshSchedule, ReplayShard
from services.replay.structures import demos_for_shard
from shared.bus import Dedup
from shared.config import RunConfig
from shared.messages import (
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
from shared.service import Service
from shared.spec import human_demos
from shared.transitions import SOURCE_POOL
from shared.wire import WireError


class ReplayService(Service):
    role = "replay"

    def __init__(self, cfg: RunConfig, spec: RunSpec, shard_id: int):
        super().__init__(cfg, str(shard_id), spec)
        if not 0 <= shard_id < cfg.replay.num_shards:
            raise ValueError(f"shard id {shard_id} not in 0..{cfg.replay.num_shards - 1} (replay.num_shards)")
        self.shard_id = shard_id
        self.shard = ReplayShard.for_run(cfg, spec.obs_dim, spec.act_dim, shard_id)
        self.dedup = Dedup()
        self._priority_sub_key = self.keys.shard_priorities(shard_id)
        self.schedule = (
            RefreshSchedule(cfg.der.refresh_interval, cfg.der.refresh_interval_s, start_s=time.monotonic())
            if cfg.der.enabled
            else None
        )
        self._refresh_in_flight = False
        self._refresh_got = 0
        self.demo_ids = self._preload_demos()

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
        self.shard.load_human_demos(cols)
        self.log.info("preloaded human demos %s (%s)", ids, r.structure)
        return ids

    def setup(self) -> None:
        self.subscribe(self.keys.shard_insert(self.shard_id), "insert")
        self.subscribe(self._priority_sub_key, "priorities")
        self.queryable(self.keys.shard_sample(self.shard_id), "sample")

    # ---- inserts (acknowledged) --------------------------------------------------------------------
    def on_insert(self, payload: bytes) -> None:
        frag = self.decode_acked(payload, ExperienceFragment)
        if self.dedup.seen(frag.sender, frag.incarnation, frag.seq):
            self.counters["duplicates"] += 1
        else:
            self.shard.add(frag.columns)
            self.counters["fragments_inserted"] += 1
        self.ack(frag.sender, frag.incarnation, [frag.seq], [])

    # ---- sampling and priorities -------------------------------------------------------------------
    def on_sample(self, payload: bytes, query: zenoh.Query) -> Message:
        req = self.decode(payload, SampleRequest)
        if self.shard.size == 0:
            return Empty(reason="shard is empty")
        s = self.shard.sample(req.batch_size)
        self.counters["batches_sampled"] += 1
        return SampleBatch(
            shard_id=self.shard_id,
            indices=s["indices"],
            uids=s["uids"],
            weights=s["weights"],
            source=s["source"],
            columns={k: s[k] for k in ("obs", "action", "reward", "next_obs", "done", "discount")},
        )

    def on_priorities(self, payload: bytes) -> None:
        upd = self.decode(payload, PriorityUpdate)
        if upd.shard_id != self.shard_id:
            raise WireError("priority_update.shard_id", f"{upd.shard_id} sent to shard {self.shard_id}")
        try:
            applied = self.shard.update_priorities(upd.indices, upd.uids, upd.priorities)
        except ValueError as e:
            raise WireError("priority_update", str(e)) from None
        self.counters["priorities_applied"] += applied
        self.counters["priorities_stale"] += len(upd.indices) - applied

    # ---- DER refresh from the pool -----------------------------------------------------------------
    def tick(self) -> bool:
        if self.schedule is None or self._refresh_in_flight:
            return False
        inserted = self.shard.inserted["agent"]
        now = time.monotonic()
        if not self.schedule.due(inserted, now):
            return False
        self.schedule.mark(inserted, now)
        self._refresh_in_flight = True
        self._refresh_got = 0
        inbox = self.inbox
        self.session.get(
            self.keys.pool_sample,
            handler=zenoh.handlers.Callback(
                lambda r: inbox.put("pool_reply", r), lambda: inbox.put("pool_done", None, control=True)
            ),
            payload=EpisodeRequest().encode(),
            timeout=5.0,
        )
        self.counters["refresh_requests"] += 1
        return True

    # An attempt that brought no episode (empty pool, pool down) is retried soon, not an interval later.
    REFRESH_RETRY_S = 1.0

    def on_pool_done(self, _: Any) -> None:
        self._refresh_in_flight = False
        if self._refresh_got == 0 and self.schedule is not None:
            self.schedule.retry(time.monotonic(), self.REFRESH_RETRY_S)

    def on_pool_reply(self, reply: Any) -> None:
        msg = self.reply_message(reply, EpisodeRecord, "refresh")
        if msg is None:
            return
        a = self.cfg.actor
        cols = nstep_episode(msg.obs, msg.action, msg.reward, msg.terminated, a.n_step, a.gamma)
        self.shard.add_demo_episode(cols, source=SOURCE_POOL)
        self._refresh_got += 1
        self.counters["refreshes"] += 1

    def stats(self) -> dict[str, Any]:
        data = super().stats()
        data["shard"] = self.shard.stats()
        data["human_demo_ids"] = self.demo_ids
        return data
