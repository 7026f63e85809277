"""Zenoh plumbing: session factory, spawn-only guard, inbox queues, acknowledged sender.

ZENOH.md pitfalls this module encodes: never fork after a session exists; publishers BLOCK;
callbacks only enqueue; put() never reports loss, so experience is acknowledged and resent.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Any

import zenoh

from shared.config import BusConfig
from shared.messages import Ack, decode_message

log = logging.getLogger("der.bus")
_session_pid: int | None = None


def zenoh_config(bus: BusConfig, listen: list[str], connect: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(bus.mode))
    if bus.mode == "peer":
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast))
    c.insert_json5("transport/link/tx/lease", str(bus.lease_ms))
    return c


def _fallback_listen(hub: str) -> str:
    """Same protocol and host as the hub, any free port."""
    proto, _, rest = hub.partition("/")
    host = rest.rsplit(":", 1)[0]
    return f"{proto}/{host}:0"


def open_session(bus: BusConfig) -> zenoh.Session:
    """Open a session; the first process on a host takes the hub endpoint, the others connect to it."""
    global _session_pid
    if _session_pid is not None and _session_pid != os.getpid():
        # Module state survived into a forked child whose parent had a session (ZENOH.md: fork is broken).
        raise RuntimeError("a Zenoh session was opened before fork; use the spawn start method")
    zenoh.init_log_from_env_or("error")
    listen, connect = list(bus.listen), list(bus.connect)
    if bus.hub and bus.mode == "peer":
        try:
            # The hub holder only listens: connecting to its own endpoint is refused (CONNECTION_TO_SELF).
            session = zenoh.open(zenoh_config(bus, [bus.hub, *listen], connect))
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
    session = zenoh.open(zenoh_config(bus, listen, connect))
    _session_pid = os.getpid()
    return session


def payload_bytes(obj: Any) -> bytes:
    """Bytes of a sample's or query's payload (b'' when none)."""
    p = getattr(obj, "payload", None)
    return b"" if p is None else p.to_bytes()


class Inbox:
    """Bounded queue filled by Zenoh callbacks, drained by the service's own thread.

    Callbacks never block: when full, the item is dropped and counted (acknowledged
    senders resend it; telemetry loses a sample).
    """

    def __init__(self, maxlen: int = 10_000):
        self._q: deque[tuple[str, Any]] = deque()
        self._maxlen = maxlen
        self.dropped = 0
        self._ready = threading.Event()

    def put(self, tag: str, item: Any) -> None:
        if len(self._q) >= self._maxlen:
            self.dropped += 1
            if hasattr(item, "drop"):
                item.drop()
            return
        self._q.append((tag, item))
        self._ready.set()

    def get(self, timeout: float) -> tuple[str, Any] | None:
        try:
            return self._q.popleft()
        except IndexError:
            self._ready.clear()
            if self._q:
                return self._q.popleft()
            self._ready.wait(timeout)
            try:
                return self._q.popleft()
            except IndexError:
                return None

    def __len__(self) -> int:
        return len(self._q)


def blocking_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA_HIGH,
        reliability=zenoh.Reliability.RELIABLE,
    )


class AckedSender:
    """Sends messages that the receiver acknowledges; resends after a timeout, counts every outcome.

    Not thread-safe except for the ack callback, which only enqueues.
    """

    def __init__(
        self,
        session: zenoh.Session,
        sender_id: str,
        ack_key: str,
        timeout_s: float,
        max_unacked: int,
        max_attempts: int,
    ):
        self._session = session
        self.sender_id = sender_id
        self._timeout_s = timeout_s
        self._max_unacked = max_unacked
        self._max_attempts = max_attempts
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._acks: deque[bytes] = deque(maxlen=100_000)
        self._pending: OrderedDict[int, list[Any]] = OrderedDict()
        self._seq = 0
        self.counts = {"sent": 0, "acked": 0, "rejected": 0, "resent": 0, "dropped": 0, "bad_acks": 0}
        self._sub = session.declare_subscriber(ack_key, lambda s: self._acks.append(payload_bytes(s)))

    def next_seq(self) -> int:
        self._seq += 1
        return self._seq

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = blocking_publisher(self._session, key)
        pub.put(payload)

    def send(self, seq: int, payload: bytes, key: str, rekey: Callable[[], str | None] | None = None) -> None:
        """Send now; `rekey` picks a new destination for a resend (e.g. another live shard)."""
        self._pending[seq] = [payload, key, time.monotonic(), 1, rekey]
        self._put(key, payload)
        self.counts["sent"] += 1

    @property
    def in_flight(self) -> int:
        return len(self._pending)

    def poll(self) -> None:
        """Apply received acks; resend or drop what timed out."""
        while self._acks:
            raw = self._acks.popleft()
            try:
                ack = decode_message(raw, (Ack,))
            except ValueError:
                self.counts["bad_acks"] += 1
                continue
            for seq in ack.accepted:
                if self._pending.pop(seq, None) is not None:
                    self.counts["acked"] += 1
            for seq, reason in ack.rejected:
                if self._pending.pop(seq, None) is not None:
                    self.counts["rejected"] += 1
                    log.warning(
                        "%s: message %d rejected by %s: %s", self.sender_id, seq, ack.receiver, reason
                    )
        now = time.monotonic()
        for seq, entry in list(self._pending.items()):
            payload, key, sent_at, attempts, rekey = entry
            if now - sent_at < self._timeout_s:
                break  # ordered by send time
            del self._pending[seq]
            if attempts >= self._max_attempts:
                self.counts["dropped"] += 1
                log.warning("%s: message %d dropped after %d attempts", self.sender_id, seq, attempts)
                continue
            new_key = rekey() if rekey else key
            if new_key is None:
                new_key = key
            self._pending[seq] = [payload, new_key, now, attempts + 1, rekey]
            self._put(new_key, payload)
            self.counts["resent"] += 1

    def wait_capacity(self, stop: threading.Event) -> None:
        """Backpressure: block while too many messages are unacknowledged."""
        while len(self._pending) >= self._max_unacked and not stop.is_set():
            self.poll()
            stop.wait(0.001)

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


class Dedup:
    """Remembers recent (sender, seq) pairs so a resent message is acknowledged but stored once."""

    def __init__(self, per_sender: int = 4096):
        self._seen: dict[str, tuple[set[int], deque[int]]] = {}
        self._per_sender = per_sender

    def seen(self, sender: str, seq: int) -> bool:
        entry = self._seen.get(sender)
        if entry is None:
            entry = self._seen[sender] = (set(), deque())
        seen, order = entry
        if seq in seen:
            return True
        seen.add(seq)
        order.append(seq)
        if len(order) > self._per_sender:
            seen.discard(order.popleft())
        return False


class LiveSet:
    """Instances of one role that hold a liveliness token now (PUT on join, DELETE on loss)."""

    def __init__(self, session: zenoh.Session, keys: Any, role: str):
        self._keys = keys
        self._members: set[str] = set()
        self._lock = threading.Lock()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_role(role), self._on_change, history=True
        )

    def _on_change(self, sample: Any) -> None:
        parsed = self._keys.parse_alive(str(sample.key_expr))
        if parsed is None:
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
