"""Zenoh plumbing: session factory, spawn-only guard, inbox queues, acknowledged sender.

ZENOH.md pitfalls this module encodes: never fork after a session exists; publishers BLOCK;
callbacks only enqueue; put() never reports loss, so experience is acknowledged and resent.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import secrets
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Any

import zenoh

from shared.config import BusConfig
from shared.keys import shard_index
from shared.messages import Ack, decode_message
from shared.security import SecurityError, diagnose, secure_endpoint, session_inserts

log = logging.getLogger("der.bus")
_session_pid: int | None = None


def zenoh_config(
    bus: BusConfig, listen: list[str], connect: list[str], role: str = "observer", run_id: str = ""
) -> zenoh.Config:
    """The session config of a service of `role` in run `run_id` (the role picks its certificate and its
    access-control identity when bus.security is on; shared.security)."""
    tls = bus.security.tls
    listen = [secure_endpoint(e, tls) for e in listen]
    connect = [secure_endpoint(e, tls) for e in connect]
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(bus.mode))
    if bus.mode == "peer":
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast))
    c.insert_json5("transport/link/tx/lease", str(bus.lease_ms))
    # Zenoh accepts messages up to 1 GiB by default. Refuse at the session what no service would accept:
    # max_message_size for the network links, and the low-pass filter, which alone also covers shared
    # memory between processes on one host (ZENOH.md). Zenoh drops those silently, so the session's limit
    # is twice the service's: a message up to that still reaches the service, which rejects and counts it
    # (and tells an acknowledged sender); only one beyond it is dropped unseen, before it costs memory.
    limit = 2 * bus.max_payload_bytes + ZENOH_HEADROOM_BYTES
    c.insert_json5("transport/link/rx/max_message_size", str(limit))
    size_filter = {"id": "der-max-payload", "flows": ["ingress"], "messages": ["put", "query", "reply"],
                   "key_exprs": ["**"], "size_limit": limit}  # fmt: skip
    c.insert_json5("low_pass_filter", json.dumps([size_filter]))
    for path, value in session_inserts(bus, role, run_id):
        c.insert_json5(path, value)
    return c


ZENOH_HEADROOM_BYTES = 64 * 1024


def new_incarnation() -> str:
    """A fresh 64-bit id for one life of a sender (16 hex digits, shared.messages.INCARNATION_PATTERN)."""
    return secrets.token_hex(8)


def _fallback_listen(hub: str) -> str:
    """Same protocol and host as the hub, any free port."""
    proto, _, rest = hub.partition("/")
    host = rest.rsplit(":", 1)[0]
    return f"{proto}/{host}:0"


def open_session(bus: BusConfig, role: str = "observer", run_id: str = "") -> zenoh.Session:
    """Open a session; the first process on a host takes the hub endpoint, the others connect to it.

    With bus.security on, a session that cannot connect with its credentials raises SecurityError with
    the reason (refused certificate, wrong password, nobody listening), never runs unconnected.
    """
    global _session_pid
    if _session_pid is not None and _session_pid != os.getpid():
        # Module state survived into a forked child whose parent had a session (ZENOH.md: fork is broken).
        raise RuntimeError("a Zenoh session was opened before fork; use the spawn start method")
    zenoh.init_log_from_env_or("error")
    listen, connect = list(bus.listen), list(bus.connect)
    if bus.hub and bus.mode == "peer":
        try:
            # The hub holder only listens: connecting to its own endpoint is refused (CONNECTION_TO_SELF).
            session = _open(bus, [bus.hub, *listen], connect, role, run_id)
            _session_pid = os.getpid()
            return session
        except zenoh.ZError as e:
            if "in use" not in str(e):
                raise
        listen = [_fallback_listen(bus.hub), *listen]
    if bus.hub:
        connect = [bus.hub, *connect]
    elif bus.mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    session = _open(bus, listen, connect, role, run_id)
    _session_pid = os.getpid()
    return session


def _open(bus: BusConfig, listen: list[str], connect: list[str], role: str, run_id: str) -> zenoh.Session:
    secured = bus.security.tls or bool(bus.security.usrpwd_file)
    try:
        return zenoh.open(zenoh_config(bus, listen, connect, role, run_id))
    except zenoh.ZError as e:
        if not secured or "in use" in str(e) or not connect:
            raise
        endpoint = secure_endpoint(connect[0], bus.security.tls)
        raise SecurityError(
            f"the {role} session could not connect with its credentials: {diagnose(endpoint, bus, role)}"
        ) from None


def payload_bytes(obj: Any) -> bytes:
    """Bytes of a sample's or query's payload (b'' when none)."""
    p = getattr(obj, "payload", None)
    return b"" if p is None else p.to_bytes()


def payload_size(obj: Any) -> int:
    """Length of a sample's, query's or reply's payload without copying it (0 when none)."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return len(obj)
    ok = getattr(obj, "ok", None)  # a query reply: its sample's payload
    p = getattr(ok if ok is not None else obj, "payload", None)
    return 0 if p is None else len(p)


class Inbox:
    """Queue filled by Zenoh callbacks, drained by the service's own thread; bounded in items and bytes.

    Callbacks never block: a data item that would pass either bound is dropped and counted by tag
    (acknowledged senders resend it, a dropped query times out at its caller, telemetry loses a sample).
    Control items (`control=True`: the end-of-replies markers a service counts its in-flight queries
    by) are never dropped: losing one would leave that count wrong for good. They are tiny and one per
    query the service itself sent, so they cannot grow the queue without bound.
    """

    def __init__(self, max_items: int = 10_000, max_bytes: int = 256 * 1024 * 1024):
        if max_items < 1 or max_bytes < 1:
            raise ValueError(f"Inbox bounds must be >= 1, got max_items={max_items}, max_bytes={max_bytes}")
        self._q: deque[tuple[str, Any, int]] = deque()
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.bytes = 0
        self.dropped = 0
        self.dropped_bytes = 0
        self.dropped_by_tag: dict[str, int] = {}
        self._lock = threading.Lock()
        # The doorbell: a raw lock, held while there is no news, released by a put. The service's thread
        # waits by acquiring it with a timeout: a C-level wait, unlike threading.Event, which builds a
        # Condition and a lock per wait (~40% of a shard's main-thread time per message when it waited
        # between messages). Not queue.SimpleQueue: on CPython 3.11 its get(timeout) waits forever once
        # a signal handler (SIGTERM's) runs past the deadline, which hung services at shutdown.
        self._bell = threading.Lock()
        self._bell.acquire()
        self._rung = False

    def put(self, tag: str, item: Any, nbytes: int | None = None, control: bool = False) -> bool:
        """Enqueue; False when the item was dropped (counted). `nbytes` defaults to its payload size.

        One item is always accepted into an empty queue, so a message as large as the byte bound passes.
        """
        size = 0 if control else (payload_size(item) if nbytes is None else int(nbytes))
        with self._lock:
            full = bool(self._q) and (len(self._q) >= self.max_items or self.bytes + size > self.max_bytes)
            accept = control or not full
            if accept:
                self._q.append((tag, item, size))
                self.bytes += size
                if not self._rung:
                    self._rung = True
                    self._bell.release()
            else:
                self.dropped += 1
                self.dropped_bytes += size
                self.dropped_by_tag[tag] = self.dropped_by_tag.get(tag, 0) + 1
        if accept:
            return True
        drop = getattr(item, "drop", None)
        if drop is not None:
            drop()  # a query: finalise it now so its caller is not left waiting for the timeout
        return False

    def _pop(self) -> tuple[str, Any] | None:
        with self._lock:
            if not self._q:
                return None
            tag, item, size = self._q.popleft()
            self.bytes -= size
            return tag, item

    def get(self, timeout: float) -> tuple[str, Any] | None:
        """The oldest item, waiting up to `timeout` s for one (0: do not wait); None when there is none
        (a wait may also end early with None: a bell rung for items already taken)."""
        got = self._pop()
        if got is not None or timeout <= 0:
            return got
        if self._bell.acquire(timeout=timeout):
            with self._lock:
                self._rung = False
            return self._pop()
        return None

    def drain(self, first: tuple[str, Any], limit: int) -> list[tuple[str, Any]]:
        """`first` and then whatever is queued now, oldest first, `limit` items at most (no waiting)."""
        out = [first]
        with self._lock:
            q = self._q
            while q and len(out) < limit:
                tag, item, size = q.popleft()
                self.bytes -= size
                out.append((tag, item))
        return out

    def __len__(self) -> int:
        return len(self._q)

    def stats(self) -> dict[str, Any]:
        return {
            "items": len(self._q),
            "bytes": self.bytes,
            "dropped": self.dropped,
            "dropped_bytes": self.dropped_bytes,
            "dropped_by_tag": dict(self.dropped_by_tag),
        }


def reply_handler(inbox: Inbox, tag: str, done_tag: str | None = None) -> zenoh.handlers.Callback:
    """Handler of a query's replies: each goes into `inbox` under `tag`, then (a control item, never
    dropped) `done_tag` when the query is over. `indirect=False`: the callback runs on Zenoh's own thread,
    which is safe because it only enqueues; zenoh-python's default starts a Python thread per query
    (1.4 ms per learner request against 0.1 ms, bench/bench_learner.py)."""
    done = (lambda: inbox.put(done_tag, None, control=True)) if done_tag else None
    return zenoh.handlers.Callback(lambda r: inbox.put(tag, r), done, indirect=False)


def blocking_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA_HIGH,
        reliability=zenoh.Reliability.RELIABLE,
    )


class AckedSender:
    """Sends messages that the receiver acknowledges; resends after a timeout, counts every outcome.

    One instance is one incarnation of a sender: its acks arrive on a key of their own, so a late ack
    meant for the previous life (whose sequence numbers restarted at 1) can never pop a message of this
    one. A resend goes to the same destination while `rekey(old_key)` says it is still there; only a
    destination that has gone gets the message moved elsewhere. Should a moved message still be acked
    by both (the first receiver was slow, not gone), the second ack is counted as `duplicate_stores`.
    Acks come from the network: an ack, deferral or rejection of a pending message counts only when it
    names a service the message was sent to (`Keys.receiver_of` of its key, or of a key it was sent to
    before a move); any other is counted in `bad_acks` and changes nothing.

    Not thread-safe except for the ack callback, which only enqueues.
    """

    MOVED_MEMORY = 10_000  # acked messages that were moved, remembered to spot a second receiver's ack
    MAX_QUEUED_ACKS = 100_000  # acks received and not yet applied; beyond, they are dropped as bad

    def __init__(
        self,
        session: zenoh.Session,
        sender_id: str,
        keys: Any,
        timeout_s: float,
        max_unacked: int,
        max_attempts: int,
        incarnation: str | None = None,
    ):
        self._session = session
        self._keys = keys
        self.sender_id = sender_id
        self.incarnation = incarnation or new_incarnation()
        self._timeout_s = timeout_s
        self._max_unacked = max_unacked
        self._max_attempts = max_attempts
        self._pubs: dict[str, zenoh.Publisher] = {}
        # Acks as they arrive (the callback only enqueues into a C queue; poll drains it).
        self._acks: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        # seq -> [payload, key, sent_at, attempts, rekey, moved, receivers it was sent to (None: any)]
        self._pending: OrderedDict[int, list[Any]] = OrderedDict()
        self._moved_acked: OrderedDict[int, str] = OrderedDict()
        self._receivers: dict[str, str | None] = {}  # key -> the service that acks what is sent on it
        self._seq = 0
        self.counts = {
            "sent": 0, "acked": 0, "rejected": 0, "resent": 0, "moved": 0, "deferred": 0, "dropped": 0,
            "bad_acks": 0, "duplicate_stores": 0,
        }  # fmt: skip
        self.ack_key = keys.ack(sender_id, self.incarnation)
        acks = self._acks
        # Rung by each ack that arrives (a raw lock held while there is no news, as Inbox's): a sender
        # waiting for room wakes when the acks come, not at the next tick of a sleep.
        self._bell = bell = threading.Lock()
        bell.acquire()

        def on_ack(sample: Any) -> None:
            if acks.qsize() < self.MAX_QUEUED_ACKS:
                acks.put(payload_bytes(sample))
                with contextlib.suppress(RuntimeError):  # rung already
                    bell.release()
            else:  # a flood on this incarnation's ack key: never let it grow memory
                self.counts["bad_acks"] += 1

        self._sub = session.declare_subscriber(self.ack_key, on_ack)

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = blocking_publisher(self._session, key)
        pub.put(payload)

    def send(
        self, seq: int, payload: bytes, key: str, rekey: Callable[[str], str | None] | None = None
    ) -> None:
        """Send now; for a resend, `rekey(key)` returns where it goes (the same key while that receiver
        is alive, another live one when it is gone, None: keep the key)."""
        self._pending[seq] = [payload, key, time.monotonic(), 1, rekey, False, (self._receiver(key),)]
        self._put(key, payload)
        self.counts["sent"] += 1

    @property
    def in_flight(self) -> int:
        return len(self._pending)

    def _receiver(self, key: str) -> str | None:
        """The service that acks messages sent on `key` (Keys.receiver_of, once per key); None: any."""
        try:
            return self._receivers[key]
        except KeyError:
            r = self._receivers[key] = self._keys.receiver_of(key)
            return r

    @staticmethod
    def _from_its_receiver(entry: list[Any], receiver: str) -> bool:
        """An ack about a pending message counts only from a service it was sent to: acks come from the
        network, and an ack (or a rejection) from anyone else would end its resends unstored."""
        return receiver in entry[6] or None in entry[6]

    def _on_ack(self, ack: Ack) -> None:
        pending = self._pending
        for seq in ack.accepted:
            entry = pending.get(seq)
            if entry is not None and not self._from_its_receiver(entry, ack.receiver):
                self.counts["bad_acks"] += 1
                continue
            if entry is not None:
                del pending[seq]
                self.counts["acked"] += 1
                if entry[5]:
                    self._moved_acked[seq] = ack.receiver
                    while len(self._moved_acked) > self.MOVED_MEMORY:
                        self._moved_acked.popitem(last=False)
            elif self._moved_acked.get(seq, ack.receiver) != ack.receiver:
                self.counts["duplicate_stores"] += 1
                log.warning("%s: message %d was stored by both %s and %s", self.sender_id, seq,
                            self._moved_acked.pop(seq), ack.receiver)  # fmt: skip
        if ack.deferred:
            # The receiver is rate-limited: resend these after retry_after_ms, without spending an attempt.
            resend_at = time.monotonic() + ack.retry_after_ms / 1000.0 - self._timeout_s
            for seq in ack.deferred:
                entry = pending.get(seq)
                if entry is not None and self._from_its_receiver(entry, ack.receiver):
                    entry[2] = resend_at
                    entry[3] = max(entry[3] - 1, 0)  # the resend it brings spends no attempt
                    self._pending.move_to_end(seq)
                    self.counts["deferred"] += 1
        for seq, reason in ack.rejected:
            entry = pending.get(seq)
            if entry is not None and not self._from_its_receiver(entry, ack.receiver):
                self.counts["bad_acks"] += 1
            elif pending.pop(seq, None) is not None:
                self.counts["rejected"] += 1
                log.warning("%s: message %d rejected by %s: %s", self.sender_id, seq, ack.receiver, reason)

    def _apply(self, raw: bytes) -> None:
        try:
            ack = decode_message(raw, (Ack,))
        except ValueError:
            self.counts["bad_acks"] += 1
            return
        if ack.incarnation != self.incarnation:
            self.counts["bad_acks"] += 1
            return
        self._on_ack(ack)

    def poll(self) -> None:
        """Apply received acks; resend or drop what timed out."""
        acks = self._acks
        while not acks.empty():  # this is its only reader: not empty means get_nowait has an item
            self._apply(acks.get_nowait())
        pending = self._pending
        if not pending:
            return
        now = time.monotonic()
        while pending:
            seq, entry = next(iter(pending.items()))  # the oldest: ordered by send time (deferred at the end)
            payload, key, sent_at, attempts, rekey, moved, receivers = entry
            if now - sent_at < self._timeout_s:
                break
            del pending[seq]
            if attempts >= self._max_attempts:
                self.counts["dropped"] += 1
                log.warning("%s: message %d dropped after %d attempts", self.sender_id, seq, attempts)
                continue
            new_key = (rekey(key) if rekey else None) or key
            if new_key != key:  # the old receiver may still ack it late: it was sent there
                moved = True
                self.counts["moved"] += 1
                receivers = (*receivers, self._receiver(new_key))
            pending[seq] = [payload, new_key, now, attempts + 1, rekey, moved, receivers]
            self._put(new_key, payload)
            self.counts["resent"] += 1

    def wait_capacity(self, stop: threading.Event) -> None:
        """Backpressure: block while too many messages are unacknowledged.

        Once the window is full it waits until a quarter of it is free again, woken by each ack that
        arrives (1 ms at most, for the resend timers): the sender then goes on in bursts that a receiver
        takes in one pass and answers with one ack. Going on at the first free slot made the receiver
        take one fragment per pass (30-40% slower in bench/bench_wire.py); sleeping 1 ms between polls
        left the sender idle while acks were waiting (~0.5 ms per window)."""
        pending, full = self._pending, self._max_unacked
        if len(pending) < full:
            return
        low = full - max(1, full // 4)
        while not stop.is_set():
            self.poll()
            if len(pending) <= low:
                return
            self._bell.acquire(timeout=0.001)

    def flush(self, timeout_s: float) -> bool:
        """Wait until everything is acknowledged (or dropped); True when nothing is pending."""
        deadline = time.monotonic() + timeout_s
        while self._pending and time.monotonic() < deadline:
            self.poll()
            time.sleep(0.002)
        return not self._pending

    def close(self) -> None:
        self._sub.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()


class _SeqWindow:
    """The seqs seen among the last `size` of one sender incarnation's seq space: a ring of bits.

    `hi` is the highest seq seen; seq s (hi - size < s <= hi) is seen when bit s % size is set."""

    __slots__ = ("hi", "bits")

    def __init__(self, size: int):
        self.hi: int | None = None
        self.bits = bytearray(size // 8)


class Dedup:
    """Remembers recent sequence numbers per sender incarnation, so a resent message is acked, stored once.

    Keyed by (sender, incarnation): a restarted sender's seqs start again at 1 under a new incarnation
    and are never mistaken for its previous life's. Bounded: for each of the `max_senders` most
    recently heard incarnations (an incarnation silent longer than every other one has stopped
    resending long ago), which of the last `per_sender` seqs below and at its highest seq it sent
    (senders number their messages in order and resend only the few they have no ack for yet); a
    seq older than that is taken as new. A bit per seq: about 0.7 KB per incarnation for 4,096 seqs,
    where a set of Python ints took about 600 KB. `stored` counts what each remembered incarnation got
    stored here.
    """

    def __init__(self, per_sender: int = 4096, max_senders: int = 1024):
        if per_sender < 1 or max_senders < 1:
            raise ValueError(f"Dedup bounds must be >= 1, got {per_sender}, {max_senders}")
        self._seen: OrderedDict[tuple[str, str], _SeqWindow] = OrderedDict()
        self.stored: dict[tuple[str, str], int] = {}
        self._per_sender = per_sender
        self._size = -(-per_sender // 8) * 8  # the bit ring, whole bytes
        self._max_senders = max_senders
        self.forgotten_senders = 0

    def seen(self, sender: str, incarnation: str, seq: int) -> bool:
        """True for a duplicate; otherwise records (sender, incarnation, seq) and returns False."""
        key = (sender, incarnation)
        w = self._seen.get(key)
        if w is None:
            w = self._seen[key] = _SeqWindow(self._size)
            self.stored[key] = 0
            while len(self._seen) > self._max_senders:
                old, _ = self._seen.popitem(last=False)
                self.stored.pop(old, None)
                self.forgotten_senders += 1
        else:
            self._seen.move_to_end(key)
        size, bits, hi = self._size, w.bits, w.hi
        i, bit = (seq % size) >> 3, 1 << (seq & 7)
        if hi is None or seq > hi:  # the window moves up to seq
            if hi is None or seq - hi >= size:
                bits[:] = bytes(len(bits))
            else:  # the bits of the seqs skipped over are a lap behind: clear them (none when in order)
                for s in range(hi + 1, seq):
                    bits[(s % size) >> 3] &= ~(1 << (s & 7)) & 0xFF
            w.hi = seq
        elif hi - seq >= self._per_sender:
            self.stored[key] += 1  # older than the window: nothing known, taken as new (not recorded)
            return False
        elif bits[i] & bit:
            return True
        bits[i] = bits[i] | bit
        self.stored[key] += 1
        return False

    def contains(self, sender: str, incarnation: str, seq: int) -> bool:
        """True when (sender, incarnation, seq) was recorded (nothing is recorded by asking)."""
        w = self._seen.get((sender, incarnation))
        if w is None:
            return False
        hi = w.hi
        if hi is None or seq > hi or hi - seq >= self._per_sender:
            return False
        return bool(w.bits[(seq % self._size) >> 3] & (1 << (seq & 7)))

    def __len__(self) -> int:
        return len(self._seen)

    def recorded(self) -> dict[tuple[str, str], list[int]]:
        """Every remembered incarnation's recorded seqs, ascending (what a resend is checked against)."""
        out: dict[tuple[str, str], list[int]] = {}
        size, n = self._size, self._per_sender
        for key, w in self._seen.items():
            if w.hi is None:
                out[key] = []
                continue
            bits = w.bits
            lo = max(w.hi - n + 1, 0)
            out[key] = [q for q in range(lo, w.hi + 1) if bits[(q % size) >> 3] & (1 << (q & 7))]
        return out

    def state(self) -> dict[str, Any]:
        """JSON-able state for a checkpoint (restored by `from_state`)."""
        return {
            "per_sender": self._per_sender,
            "max_senders": self._max_senders,
            "forgotten_senders": self.forgotten_senders,
            "senders": [
                [sender, inc, w.hi, w.bits.hex(), self.stored[(sender, inc)]]
                for (sender, inc), w in self._seen.items()
            ],
        }

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> Dedup:
        d = cls(int(state["per_sender"]), int(state["max_senders"]))
        d.forgotten_senders = int(state["forgotten_senders"])
        for entry in state["senders"]:
            if len(entry) == 4:  # a checkpoint from before the bit ring: the seqs themselves, oldest first
                sender, inc, seqs, stored = entry
                for seq in seqs:
                    d.seen(str(sender), str(inc), int(seq))
            else:
                sender, inc, hi, bits_hex, stored = entry
                w = d._seen[(str(sender), str(inc))] = _SeqWindow(d._size)
                w.hi = None if hi is None else int(hi)
                bits = bytes.fromhex(bits_hex)
                if len(bits) != len(w.bits):
                    raise ValueError(
                        f"dedup state of {sender}/{inc}: {len(bits)} bytes of bits, expected {len(w.bits)}"
                    )
                w.bits[:] = bits
            d.stored[(str(sender), str(inc))] = int(stored)
        return d


class LiveSet:
    """Instances of one role that hold a liveliness token now (PUT on join, DELETE on loss).

    Liveliness keys are untrusted input: a key that is not one der declares (Keys.parse_alive), or whose
    instance `accept` refuses (for shards: an index outside the run's configured ones), is counted in
    `rejected` and never becomes a member, so callers can use members as they are.
    """

    def __init__(
        self, session: zenoh.Session, keys: Any, role: str, accept: Callable[[str], bool] | None = None
    ):
        self._keys = keys
        self._role = role
        self._accept = accept
        self._members: set[str] = set()
        self._lock = threading.Lock()
        self.rejected = 0  # liveliness events (PUT or DELETE) of refused keys
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_role(role), self._on_change, history=True
        )

    @classmethod
    def shards(cls, session: zenoh.Session, keys: Any, num_shards: int) -> LiveSet:
        """The run's live replay shards: members are "0".."num_shards-1" only."""
        return cls(session, keys, "replay", accept=lambda inst: shard_index(inst, num_shards) is not None)

    def _on_change(self, sample: Any) -> None:
        parsed = self._keys.parse_alive(str(sample.key_expr))
        if (
            parsed is None
            or parsed[0] != self._role
            or (self._accept is not None and not self._accept(parsed[1]))
        ):
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._members.add(parsed[1])
            else:
                self._members.discard(parsed[1])

    def members(self) -> list[str]:
        with self._lock:
            return sorted(self._members)

    def close(self) -> None:
        self._sub.undeclare()

    undeclare = close
