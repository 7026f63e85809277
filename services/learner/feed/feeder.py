"""The learner's feeder: a child process that keeps the learner's sample queries in flight, decodes,
validates and normalises the replies into shared-memory slots, and publishes the priorities the
trainer writes back. The learner process itself then only trains.

Why a process: with one torch thread and small nets every op is short, and in one process the decoding,
the normalising and Zenoh's callbacks all take the GIL between the training thread's ops. A helper
thread changed nothing (docs/benchmarks.md); in its own process that work runs on another core.

The slots (`FeedSlots`): each holds one batch as packed rows (observations already normalised), its
importance weights and the |TD| the trainer writes back. A slot belongs to the feeder until it posts
a ready record (slot, rows, shard), then to the trainer until it posts a returned record (slot,
done): done, the |TD| is written, send it as priorities; not done, free the slot without them.

The per-batch records go over two record pipes (records.py: 8 bytes, one syscall, no wake-up); the
rest over two Connections (pickled tuples, never from the network):
- trainer -> feeder: ("want", bool) sample or not; ("norm", mean, std, clip) normaliser statistics
  for the batches decoded from now on; ("seed", int) the seed of its choice of shards (from the
  learner's RNG, which a resumed learner restores: the choices go on, not over); ("stop",).
- feeder -> trainer: ("ready",) once its session is open; ("rejected", field, reason) a reply that
  failed validation; ("refused", field, reason) a shard's ErrorReply; ("counts", {...}) its counters,
  at most every COUNTS_EVERY_S; ("fatal", text) before it exits on an error; ("integrity", text) a
  sampled row that does not fit the episode its stamp names (debug.integrity: integrity.py).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import random
import signal
import threading
import time
import traceback
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import zenoh

from services.learner.feed.integrity import AuditResult, TransitionAudit
from services.learner.feed.records import RecordReader, RecordWriter, pack_ready, unpack_returned
from shared.bus.inbox import Inbox
from shared.bus.liveness import LiveSet
from shared.bus.session import blocking_publisher, open_session, payload_bytes
from shared.config import RunConfig
from shared.normalize import normalize_with
from shared.protocol.fast_codecs import decode_sample_reply
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Empty,
    EpisodeRecord,
    ErrorReply,
    PriorityUpdate,
    RunSpec,
    SampleBatch,
    SampleRequest,
    decode_message,
)
from shared.protocol.stamps import sender_key
from shared.protocol.transitions import pack_columns, row_layout, row_width
from shared.protocol.wire import WireError

log = logging.getLogger("der.learner.feeder")
COUNTS_EVERY_S = 0.5
IDLE_WAIT_S = 0.005
# While the trainer holds batches, the loop looks at the returned records at least this often (the
# trainer never wakes it: a returned slot waits this long at most before its priorities go out).
RETURN_POLL_S = 0.001
# A shard's Empty(retry_after_ms) holds sampling from that shard alone, and never longer than this: the
# shards ask for 50 ms; a longer ask is a peer's, and one shard must not stall the learner on the others.
MAX_HOLD_S = 1.0


class FeedSlots:
    """`n` batch slots of up to `batch` rows in one shared-memory block (created, or attached by name)."""

    def __init__(self, n: int, batch: int, obs_dim: int, act_dim: int, name: str | None = None):
        self.n, self.batch, self.obs_dim = int(n), int(batch), int(obs_dim)
        self.width = row_width(obs_dim, act_dim)
        layout = row_layout(obs_dim, act_dim)
        self.obs_spans = (layout["obs"], layout["next_obs"])  # the columns the feeder normalises
        self._rows_bytes = self.batch * self.width * 4
        self.slot_bytes = self._rows_bytes + 2 * self.batch * 4
        size = self.n * self.slot_bytes
        self.owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=self.owner, size=size if self.owner else 0)
        if self.shm.size < size:
            self.shm.close()
            raise ValueError(f"shared memory {name}: {self.shm.size} bytes < {size} for {n} slots")
        self.name = self.shm.name

    def _at(self, slot: int) -> int:
        if not 0 <= slot < self.n:
            raise IndexError(f"slot {slot} not in [0, {self.n})")
        return slot * self.slot_bytes

    def rows(self, slot: int, n: int) -> np.ndarray:
        return np.ndarray((n, self.width), np.float32, self.shm.buf, self._at(slot))

    def weights(self, slot: int, n: int) -> np.ndarray:
        return np.ndarray((n,), np.float32, self.shm.buf, self._at(slot) + self._rows_bytes)

    def td(self, slot: int, n: int) -> np.ndarray:
        return np.ndarray((n,), np.float32, self.shm.buf, self._at(slot) + self._rows_bytes + 4 * self.batch)

    def close(self) -> None:
        with contextlib.suppress(BufferError):  # a view is still alive: the mapping goes with the process
            self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()


class Feeder:
    """The feeder's loop (in the child process): queries out, decoded batches into slots, priorities out."""

    def __init__(self, cfg: RunConfig, spec: RunSpec, slots: FeedSlots, to_trainer: Connection,
                 from_trainer: Connection, parent_pid: int, ready: RecordWriter,
                 returned: RecordReader | None):  # fmt: skip
        self.cfg, self.spec, self.slots = cfg, spec, slots
        self.keys = Keys(cfg.run_id)
        self.out, self.ctl = to_trainer, from_trainer
        self.ready, self.returned = ready, returned
        self.parent_pid = parent_pid
        self.inbox = Inbox(max_bytes=cfg.bus.max_payload_bytes * 4 + 1)
        self.rng = random.Random(cfg.seed + 99)
        self.free: collections.deque[int] = collections.deque(range(slots.n))
        self.pending: dict[int, tuple[str, int]] = {}  # query id -> (shard, slot), counted in flight
        self.reserved: dict[int, tuple[str, int]] = {}  # every unfinished query, abandoned ones too
        self.filled: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}  # slot -> (shard, indices, uids)
        self.want = False
        self.held: dict[str, float] = {}  # shard -> monotonic time until which it is not sampled
        self.stats_norm: tuple[np.ndarray, np.ndarray, float] | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self._next_query = 0
        self._pubs: dict[int, Any] = {}
        self._sent_counts: dict[str, int] = {}
        self._last_counts = 0.0
        self.stopping = False
        a = cfg.actor
        self.audit = (
            TransitionAudit(spec.obs_dim, spec.act_dim, a.n_step, a.gamma) if cfg.debug.integrity else None
        )
        self._audited_senders: set[int] = set()  # whose rows the audit has checked
        self._audit_sub: Any = None  # its subscriber to the workers' whole episodes

    # ---- the loop --------------------------------------------------------------------------------
    def run(self) -> None:
        self.session = open_session(self.cfg.bus, "learner", self.cfg.run_id)
        try:
            self.shards = LiveSet.shards(self.session, self.keys, self.cfg.replay.num_shards)
            if self.audit is not None:
                inbox = self.inbox
                self._audit_sub = self.session.declare_subscriber(
                    self.keys.debug_episodes, lambda s: inbox.put("audit_episode", payload_bytes(s))
                )
            threading.Thread(
                target=forward_pipe,
                args=(self.ctl, self.inbox, "control", ("stop",), ("stop",)),
                name="der-feeder-control",
                daemon=True,
            ).start()
            self.out.send(("ready",))
            while not self.stopping:
                self._take_returned()
                self._request()
                item = self.inbox.get(RETURN_POLL_S if self.filled else IDLE_WAIT_S)
                if item is not None:
                    for tag, value in self.inbox.drain(item, 64):
                        getattr(self, f"on_{tag}")(value)
                now = time.monotonic()
                if now - self._last_counts >= COUNTS_EVERY_S:
                    self._last_counts = now
                    self._send_counts()
                    if os.getppid() != self.parent_pid:
                        log.warning("learner %d is gone; feeder stops", self.parent_pid)
                        return
            self._send_counts()
        finally:
            if self._audit_sub is not None:
                self._audit_sub.undeclare()
            for pub in self._pubs.values():
                pub.undeclare()
            self.shards.close()
            self.session.close()

    def _send_counts(self) -> None:
        counts = {**self.counters, "in_flight": len(self.pending)}
        if counts != self._sent_counts:
            self._sent_counts = counts
            self.out.send(("counts", counts))

    # ---- queries ---------------------------------------------------------------------------------
    def _request(self) -> None:
        if not self.want:
            return
        rif = self.cfg.learner.requests_in_flight
        live = self.shards.members()
        if self.pending:
            self._abandon_lost(live)
        if self.held:
            live = self._not_held(live)
        while len(self.pending) < rif and self.free and live:
            shard = self.rng.choice(live)
            slot = self.free.popleft()
            qid = self._next_query = self._next_query + 1
            self.pending[qid] = self.reserved[qid] = (shard, slot)
            self.session.get(
                self.keys.shard_sample(int(shard)),
                handler=self._handler(qid),
                payload=SampleRequest(batch_size=self.cfg.learner.train_batch_size).encode(),
                timeout=self.cfg.learner.sample_timeout_s,
            )
            self.counters["sample_requests"] += 1

    def _not_held(self, live: list[str]) -> list[str]:
        """The live shards not held now; holds that ran out are dropped."""
        now = time.monotonic()
        for shard in [s for s, until in self.held.items() if until <= now]:
            del self.held[shard]
        return [s for s in live if s not in self.held] if self.held else live

    def hold(self, shard: str, retry_after_ms: int) -> None:
        """Sample `shard` again only after `retry_after_ms` (capped at MAX_HOLD_S); the others go on."""
        until = time.monotonic() + min(retry_after_ms / 1000.0, MAX_HOLD_S)
        self.held[shard] = max(self.held.get(shard, 0.0), until)
        if retry_after_ms / 1000.0 > MAX_HOLD_S:
            self.counters["sample_hold_capped"] += 1

    def _handler(self, qid: int) -> zenoh.handlers.Callback:
        """Query `qid`'s replies and its end into the inbox (on Zenoh's thread: it only enqueues; direct, as
        an indirect callback starts a Python thread per query)."""
        inbox = self.inbox
        return zenoh.handlers.Callback(
            lambda r: inbox.put("reply", (qid, r), nbytes=_reply_size(r)),
            lambda: inbox.put("query_done", qid, control=True),
            indirect=False,
        )

    def _abandon_lost(self, live: list[str]) -> None:
        """Stop counting queries to shards that left as in flight: a shard killed with queries pending never
        answers them, and waiting for their timeout would stall training on the other shards. Their slots
        stay reserved until the query ends (a late reply is still used)."""
        lost = [q for q, (shard, _) in self.pending.items() if shard not in live]
        for q in lost:
            del self.pending[q]
        self.counters["sample_abandoned"] += len(lost)

    def on_query_done(self, qid: int) -> None:
        self.pending.pop(qid, None)
        entry = self.reserved.pop(qid, None)
        if entry is not None:
            self.free.append(entry[1])  # no batch came into it (empty, refused, failed, timed out)

    def on_reply(self, item: tuple[int, Any]) -> None:
        qid, reply = item
        entry = self.reserved.get(qid)
        if entry is None:
            return
        shard, slot = entry
        if reply.ok is None:
            self.counters["sample_errors"] += 1
            log.debug("sample query to shard %s failed: %s", shard, payload_bytes(reply.err))
            return
        try:
            msg = decode_sample_reply(payload_bytes(reply.ok), self.spec, self.cfg.bus.max_payload_bytes)
            if isinstance(msg, SampleBatch):
                self._fill(shard, slot, msg)
                # The slot is the trainer's now, and comes back free through its returned record only: the
                # query's end (which may come after the trainer gave the slot back) must not free it again.
                del self.reserved[qid]
        except WireError as e:
            self.counters["rejected.batch"] += 1
            self.out.send(("rejected", e.field, e.reason))
            return
        if isinstance(msg, ErrorReply):
            self.counters["sample_errors"] += 1
            self.out.send(("refused", msg.field, msg.reason))
        elif isinstance(msg, Empty):
            self.counters["sample_empty"] += 1
            if msg.retry_after_ms:  # a rate-limited shard: ask it again a little later, never spin
                self.counters["sample_rate_limited"] += 1
                self.hold(shard, msg.retry_after_ms)

    def _fill(self, shard: str, slot: int, msg: SampleBatch) -> None:
        if slot in self.filled:
            raise WireError("sample_batch", "a second batch in reply to one sample query")
        if msg.shard_id != int(shard):
            raise WireError("sample_batch.shard_id", f"{msg.shard_id} in a reply from shard {shard}")
        block = pack_columns(msg.columns).block  # packed already when decoded from the wire: no copy
        n, cap = block.shape[0], self.slots.batch
        if n > cap:
            raise WireError("sample_batch.columns", f"{n} rows > the {cap} requested")
        if (msg.weights < 0).any():  # NaN and inf are refused by the decoder already
            raise WireError("sample_batch.weights", "importance weights must be >= 0")
        if self.audit is not None:
            self._audit(shard, block, msg.stamps)
        rows = self.slots.rows(slot, n)
        rows[:] = block
        if self.stats_norm is not None:
            mean, std, clip = self.stats_norm
            for a, b in self.slots.obs_spans:
                rows[:, a:b] = normalize_with(block[:, a:b], mean, std, clip)
        self.slots.weights(slot, n)[:] = msg.weights
        self.filled[slot] = (int(shard), msg.indices, msg.uids)
        self.counters["batches"] += 1
        self.ready.put(pack_ready(slot, n, int(shard)))

    # ---- debug.integrity ---------------------------------------------------------------------------
    def on_audit_episode(self, payload: bytes) -> None:
        """A worker's whole episode: the rows stamped with it are checked against it (those sampled
        before it came, now)."""
        try:
            ep = decode_message(payload, (EpisodeRecord,), self.spec, self.cfg.bus.max_payload_bytes)
        except WireError as e:
            self.counters["rejected.audit_episode"] += 1
            log.warning("debug.integrity: refused an episode: %s", e)
            return
        assert isinstance(ep, EpisodeRecord) and self.audit is not None  # noqa: S101
        key = sender_key(ep.sender, ep.incarnation)
        self.counters["integrity_episodes"] += 1
        found = self.audit.add_episode(key, ep.episode_id, ep.obs, ep.action, ep.reward, ep.terminated)
        self._audit_found(found, "held rows")

    def _audit(self, shard: str, block: np.ndarray, stamps: np.ndarray | None) -> None:
        """Check a batch's raw rows against the episodes their stamps name; a misfit stops the run."""
        assert self.audit is not None  # noqa: S101
        if stamps is None:
            self.counters["integrity_unstamped_batches"] += 1
            return
        self._audit_found(self.audit.check(block, stamps), f"a batch of shard {shard}")

    def _audit_found(self, found: AuditResult, where: str) -> None:
        c = self.counters
        self._audited_senders |= found.senders
        c["integrity_senders"] = len(self._audited_senders)
        for name in ("checked", "held", "unverified", "unstamped"):
            c[f"integrity_{name}"] += getattr(found, name)
        c["integrity_held_now"] = self.audit.held_rows if self.audit is not None else 0
        if found.mismatches:
            c["integrity_mismatches"] += len(found.mismatches)
            text = f"{len(found.mismatches)} sampled rows ({where}) do not fit the episodes their stamps " + (
                "name: " + "; ".join(found.mismatches[:3])
            )
            log.error("debug.integrity: %s", text)
            self.out.send(("integrity", text))

    # ---- the trainer's messages ------------------------------------------------------------------
    def _take_returned(self) -> None:
        """The slots the trainer gave back since the last look: priorities out, slots free."""
        if self.returned is None:
            return
        records = self.returned.take()
        if records is None:  # the trainer closed its end: it is stopping ("stop" comes on the control pipe)
            self.returned = None
            return
        for record in records:
            self.on_returned(record)

    def on_returned(self, record: int) -> None:
        slot, done = unpack_returned(record)
        if done:
            self._send_priorities(slot)
        else:
            self._release(slot)

    def on_control(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "want":
            self.want = bool(msg[1])
        elif kind == "norm":
            self.stats_norm = (np.asarray(msg[1], np.float64), np.asarray(msg[2], np.float64), float(msg[3]))
        elif kind == "seed":
            self.rng.seed(int(msg[1]))
            self.counters["feeder_seed"] = int(msg[1])
        elif kind == "stop":
            self.stopping = True

    def _release(self, slot: int) -> tuple[int, np.ndarray, np.ndarray] | None:
        entry = self.filled.pop(slot, None)
        if entry is not None:
            self.free.append(slot)
        return entry

    def _send_priorities(self, slot: int) -> None:
        entry = self._release(slot)
        if entry is None:
            return
        shard, indices, uids = entry
        td = self.slots.td(slot, len(indices)).copy()
        pub = self._pubs.get(shard)
        if pub is None:
            pub = self._pubs[shard] = blocking_publisher(self.session, self.keys.shard_priorities(shard))
        try:
            pub.put(PriorityUpdate(shard_id=shard, indices=indices, uids=uids, priorities=td).encode())
            self.counters["priority_updates"] += 1
        except Exception as e:  # a lost update only leaves the old priorities
            self.counters["priority_errors"] += 1
            log.debug("priority update to shard %d not sent: %s", shard, e)


def forward_pipe(
    conn: Connection, inbox: Inbox, tag: str, on_eof: tuple[Any, ...], last: tuple[str, ...]
) -> None:
    """A pipe's messages into `inbox` as control items (never dropped); `on_eof` when the other end is gone.
    Returns after a message whose kind is in `last`, or `on_eof`. Run it in a thread of its own: it only
    waits on the pipe."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            msg = on_eof
        inbox.put(tag, msg, control=True)
        if msg is on_eof or msg[0] in last:
            conn.close()
            return


def _reply_size(reply: Any) -> int:
    ok = reply.ok
    return 0 if ok is None or ok.payload is None else len(ok.payload)


def feeder_main(cfg_json: str, spec: RunSpec, shm_name: str, n_slots: int, to_trainer: Connection,
                from_trainer: Connection, ready: Connection, returned: Connection, parent_pid: int,
                log_level: str) -> None:  # fmt: skip
    """Entry point of the spawned feeder process."""
    from shared.service.cli import setup_logging

    setup_logging(log_level)
    # The learner decides: it sends ("stop",). A Ctrl-C or a SIGTERM to the process group reaches the
    # learner too, which then stops cleanly (a feeder dying first would make that a crash). An orphan
    # stops by itself (its pipe closes, its parent pid changes).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    cfg = RunConfig.model_validate_json(cfg_json)
    slots = FeedSlots(n_slots, cfg.learner.train_batch_size, spec.obs_dim, spec.act_dim, name=shm_name)
    try:
        Feeder(cfg, spec, slots, to_trainer, from_trainer, parent_pid, RecordWriter(ready),
               RecordReader(returned)).run()  # fmt: skip
    except BaseException:
        with contextlib.suppress(OSError):
            to_trainer.send(("fatal", traceback.format_exc()))
        raise
    finally:
        slots.close()
