"""Delivery of experience that must not be lost: `AckedSender` keeps each message until its receiver
acknowledges it and resends after a timeout (put() never reports loss); `Dedup` drops what a resend
delivered twice, per sender and sequence window.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import zenoh

from shared.bus.session import blocking_publisher, new_incarnation, payload_bytes
from shared.protocol.messages import Ack, decode_message

log = logging.getLogger("der.bus")


class AckedSender:
    """Sends messages that the receiver acknowledges; resends after a timeout, counts every outcome.

    One instance is one incarnation of a sender: its acks arrive on a key of their own, so a late ack
    meant for the previous life (whose sequence numbers restarted at 1) can never pop a message of this
    one. A resend goes to the same destination while `rekey(old_key)` says it is still there; only a
    destination that has gone gets the message moved elsewhere. Should a moved message still be acked
    by both (the first receiver was slow, not gone), the second ack is counted as `duplicate_stores`.
    A resend spends one of `max_attempts` only while the network is known to work (some receiver acked
    since the message last went out, and `rekey` found a live receiver); otherwise it is `held`: resent
    as often, no attempt spent. So a partition of any length drops nothing (the window fills and the
    sender waits), and only a receiver that stays deaf while others answer gets a message dropped.
    Acks come from the network: an ack, deferral or rejection of a pending message counts only when it
    names a service the message was sent to (`Keys.receiver_of` of its key, or of a key it was sent to
    before a move); any other is counted in `bad_acks` and changes nothing.

    Not thread-safe except for the ack callback, which only enqueues.
    """

    MOVED_MEMORY = 10_000  # acked messages that were moved, remembered to spot a second receiver's ack
    MAX_QUEUED_ACKS = 100_000  # acks received and not yet applied; beyond, they are dropped as bad
    MAX_QUEUED_ACK_BYTES = 64 * 1024 * 1024  # ... and their bytes (an ack over Ack.MAX_BYTES never queues)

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
        self._heard_at = -float("inf")  # when a receiver last acked, deferred or rejected a pending message
        self.counts = {
            "sent": 0, "acked": 0, "rejected": 0, "resent": 0, "moved": 0, "deferred": 0, "dropped": 0,
            "bad_acks": 0, "duplicate_stores": 0, "held": 0,
        }  # fmt: skip
        self.ack_key = keys.ack(sender_id, self.incarnation)
        acks = self._acks
        # The bytes queued are in - out, each side written by one thread only (the callback, poll).
        self._ack_bytes_in = self._ack_bytes_out = 0
        ack_limit = Ack.MAX_BYTES or self.MAX_QUEUED_ACK_BYTES
        # Rung by each ack that arrives (a raw lock held while there is no news, as Inbox's): a sender
        # waiting for room wakes when the acks come, not at the next tick of a sleep.
        self._bell = bell = threading.Lock()
        bell.acquire()

        def on_ack(sample: Any) -> None:
            size = len(sample.payload)
            queued = self._ack_bytes_in - self._ack_bytes_out
            if (size <= ack_limit and acks.qsize() < self.MAX_QUEUED_ACKS
                    and queued + size <= self.MAX_QUEUED_ACK_BYTES):  # fmt: skip
                self._ack_bytes_in += size
                acks.put(payload_bytes(sample))
                with contextlib.suppress(RuntimeError):  # rung already
                    bell.release()
            else:  # too big for an ack, or a flood on this incarnation's ack key: never let it grow memory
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
        is alive, another live one when it is gone), or None when no receiver is live: the resend then goes
        to `key` again and spends no attempt (`held`). Without `rekey` a resend always goes to `key`."""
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
                self._heard_at = time.monotonic()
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
                    self._heard_at = time.monotonic()
        for seq, reason in ack.rejected:
            entry = pending.get(seq)
            if entry is not None and not self._from_its_receiver(entry, ack.receiver):
                self.counts["bad_acks"] += 1
            elif pending.pop(seq, None) is not None:
                self.counts["rejected"] += 1
                self._heard_at = time.monotonic()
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
            body = acks.get_nowait()
            self._ack_bytes_out += len(body)
            self._apply(body)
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
            new_key = key if rekey is None else rekey(key)
            # An attempt is spent only when the network is known to work: some receiver acknowledged
            # something since this message last went out, and rekey found a live one. In a partition
            # neither holds, so the message is resent as often, but held (no attempt spent) for as
            # long as it lasts; only a receiver that others' acks show to be deaf uses up its attempts.
            spend = new_key is not None and self._heard_at >= sent_at
            if new_key is None:
                new_key = key
            if spend and attempts >= self._max_attempts:
                self.counts["dropped"] += 1
                log.warning("%s: message %d dropped after %d attempts", self.sender_id, seq, attempts)
                continue
            if new_key != key:  # the old receiver may still ack it late: it was sent there
                moved = True
                self.counts["moved"] += 1
                receivers = (*receivers, self._receiver(new_key))
            if not spend:
                self.counts["held"] += 1
            pending[seq] = [payload, new_key, now, attempts + spend, rekey, moved, receivers]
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
