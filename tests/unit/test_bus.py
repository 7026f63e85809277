"""Pure parts of the bus: de-duplication by sender incarnation, the inbox's item and byte bounds."""

from __future__ import annotations

import signal
import threading
import time

import pytest

from shared.bus import Dedup, Inbox, new_incarnation

pytestmark = pytest.mark.unit


def test_dedup_is_keyed_by_incarnation() -> None:
    d = Dedup()
    a, b = new_incarnation(), new_incarnation()
    assert a != b and len(a) == 16
    assert [d.seen("w0", a, s) for s in (1, 2, 1)] == [False, False, True]
    # A restarted sender: the same seqs under a new incarnation are new messages.
    assert [d.seen("w0", b, s) for s in (1, 2)] == [False, False]
    assert d.stored == {("w0", a): 2, ("w0", b): 2}


def test_dedup_is_bounded_per_sender_and_in_senders() -> None:
    d = Dedup(per_sender=3, max_senders=2)
    for s in range(1, 6):
        assert not d.seen("w0", "i0", s)
    assert d.seen("w0", "i0", 5) and d.seen("w0", "i0", 3)
    assert not d.seen("w0", "i0", 1)  # fell out of the window of 3
    d.seen("w1", "i1", 1)
    d.seen("w0", "i0", 9)  # w0 heard most recently
    d.seen("w2", "i2", 1)  # a third sender: the least recently heard (w1) is forgotten
    assert len(d) == 2 and d.forgotten_senders == 1
    assert ("w1", "i1") not in d.stored
    assert not d.seen("w1", "i1", 1)


def test_dedup_state_round_trip() -> None:
    d = Dedup(per_sender=4, max_senders=8)
    for s in (1, 2, 3, 5, 8):
        d.seen("w0", "i0", s)
    d.seen("w1", "i1", 7)
    r = Dedup.from_state(d.state())
    assert r.state() == d.state()
    assert r.seen("w0", "i0", 8) and r.seen("w1", "i1", 7) and not r.seen("w0", "i0", 1)


def test_inbox_bounds_bytes_and_counts_drops_by_tag() -> None:
    box = Inbox(max_items=100, max_bytes=1000)
    assert box.put("insert", b"x" * 600)
    assert not box.put("insert", b"y" * 600)  # would pass the byte bound
    assert box.put("priorities", b"z" * 300)
    assert box.stats() == {
        "items": 2, "bytes": 900, "dropped": 1, "dropped_bytes": 600, "dropped_by_tag": {"insert": 1},
    }  # fmt: skip
    assert box.get(0.0) == ("insert", b"x" * 600)
    assert box.bytes == 300
    assert box.put("insert", b"y" * 600)


def test_inbox_accepts_one_item_larger_than_the_bound_when_empty() -> None:
    box = Inbox(max_items=10, max_bytes=100)
    assert box.put("insert", b"x" * 500)  # a single max-size message must still get through
    assert not box.put("insert", b"x")


def test_inbox_never_drops_control_markers() -> None:
    box = Inbox(max_items=2, max_bytes=10)
    assert box.put("batch", b"12345678")
    assert box.put("batch", b"12")
    assert not box.put("batch", b"1")
    for _ in range(5):
        assert box.put("batch_done", None, control=True)
    got = [box.get(0.0) for _ in range(7)]
    assert [t for t, _ in got] == ["batch", "batch"] + ["batch_done"] * 5
    assert box.get(0.0) is None and box.dropped == 1


class _Query:
    def __init__(self) -> None:
        self.dropped = False

    def drop(self) -> None:
        self.dropped = True


def test_inbox_finalises_a_dropped_query() -> None:
    box = Inbox(max_items=1)
    box.put("stats", _Query())
    q = _Query()
    assert not box.put("stats", q)
    assert q.dropped


def test_inbox_drain_takes_what_is_queued_oldest_first_up_to_the_limit() -> None:
    box = Inbox(max_items=100, max_bytes=10_000)
    for i in range(10):
        box.put("insert", bytes([i]) * 10)
    first = box.get(0.0)
    assert first == ("insert", bytes([0]) * 10) and len(box) == 9 and box.bytes == 90
    got = box.drain(first, limit=4)
    assert [item[0] for _, item in got] == [0, 1, 2, 3] and len(box) == 6 and box.bytes == 60
    rest = box.drain(box.get(0.0), limit=100)
    assert [item[0] for _, item in rest] == [4, 5, 6, 7, 8, 9] and len(box) == 0 and box.bytes == 0
    assert box.get(0.0) is None and box.get(0.01) is None


def test_inbox_wait_ends_when_a_signal_handler_runs_past_its_deadline() -> None:
    """SIGTERM's handler runs inside a service's wait for messages; the wait must still end on time
    (queue.SimpleQueue.get(timeout) on CPython 3.11 then waits forever: it hung services at shutdown)."""
    box = Inbox()
    rescue = threading.Timer(3.0, lambda: box.put("rescue", b""))  # ends a wait that would never end
    old = signal.signal(signal.SIGALRM, lambda *_: time.sleep(0.02))  # a handler slower than the wait
    try:
        rescue.start()
        signal.setitimer(signal.ITIMER_REAL, 0.002)
        t0 = time.monotonic()
        assert box.get(0.005) is None
        assert time.monotonic() - t0 < 1.0
    finally:
        rescue.cancel()
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
