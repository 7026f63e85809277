"""Pure parts of the bus: de-duplication by sender incarnation, the inbox's item and byte bounds."""

from __future__ import annotations

import signal
import threading
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.bus.delivery import Dedup
from shared.bus.inbox import Inbox
from shared.bus.session import new_incarnation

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
    # The rescue ends a wait that would never end; the bound leaves room for a machine so busy that this
    # test waits seconds for a core (`make test` runs the unit group at the lowest CPU priority).
    rescue = threading.Timer(10.0, lambda: box.put("rescue", b""))
    old = signal.signal(signal.SIGALRM, lambda *_: time.sleep(0.02))  # a handler slower than the wait
    try:
        rescue.start()
        signal.setitimer(signal.ITIMER_REAL, 0.002)
        t0 = time.monotonic()
        assert box.get(0.005) is None
        assert time.monotonic() - t0 < 5.0
    finally:
        rescue.cancel()
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class _NaiveWindow:
    """The reference: every seq ever recorded, and a seq is known while it is within `size` of the highest."""

    def __init__(self, size: int):
        self.size, self.got, self.hi = size, set(), None

    def seen(self, seq: int) -> bool:
        if self.hi is not None and self.hi - seq >= self.size:
            return False  # too old to know: taken as new, not recorded
        if seq in self.got:
            return True
        self.got.add(seq)
        self.hi = seq if self.hi is None else max(self.hi, seq)
        return False


@settings(max_examples=300)
@given(
    size=st.integers(1, 40),
    steps=st.lists(
        st.tuples(st.sampled_from(["next", "resend", "jump", "old"]), st.integers(0, 200)), max_size=300
    ),
)
def test_dedup_agrees_with_a_naive_window_on_in_order_sends_resends_and_jumps(
    size: int, steps: list[tuple[str, int]]
) -> None:
    d, ref = Dedup(per_sender=size), _NaiveWindow(size)
    hi = 0
    for kind, k in steps:
        if kind == "next":
            seq = hi + 1
        elif kind == "resend":
            seq = max(0, hi - k % (size + 3))  # around the window's edge
        elif kind == "jump":
            seq = hi + 1 + k
        else:
            seq = max(0, hi - k)
        hi = max(hi, seq)
        assert d.contains("w", "i", seq) == (ref.hi is not None and ref.hi - seq < size and seq in ref.got)
        assert d.seen("w", "i", seq) == ref.seen(seq), (kind, seq)
    assert Dedup.from_state(d.state()).state() == d.state()


def test_dedup_memory_per_sender_stays_small_however_many_seqs_it_has_seen() -> None:
    import tracemalloc

    tracemalloc.start()
    try:
        d = Dedup()  # 4,096 seqs per sender
        before = tracemalloc.get_traced_memory()[0]
        for seq in range(1, 20_001):
            for w in ("w0", "w1"):
                d.seen(w, "0123456789abcdef", seq)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert grown < 2 * 4096, f"{grown} bytes for 2 senders"  # a set of ints took ~600 KB per sender
    assert d.seen("w0", "0123456789abcdef", 20_000 - 4095) and not d.contains(
        "w0", "0123456789abcdef", 20_000 - 4096
    )


def test_dedup_restores_a_checkpoint_of_the_old_format_and_refuses_a_wrong_bit_count() -> None:
    old = {"per_sender": 4, "max_senders": 8, "forgotten_senders": 1, "senders": [["w0", "i0", [5, 6, 8], 7]]}
    d = Dedup.from_state(old)
    assert d.seen("w0", "i0", 8) and d.seen("w0", "i0", 5) and not d.seen("w0", "i0", 7)
    assert d.stored[("w0", "i0")] == 8 and d.forgotten_senders == 1
    bad = d.state()
    bad["senders"][0][3] = "0000"
    with pytest.raises(ValueError, match="2 bytes of bits, expected 1"):
        Dedup.from_state(bad)


def test_dedup_lists_what_it_recorded_within_its_window() -> None:
    d = Dedup(per_sender=5)
    for seq in (1, 2, 4, 7, 9):
        d.seen("w0", "i0", seq)
    d.seen("w1", "i1", 3)
    assert d.recorded() == {("w0", "i0"): [7, 9], ("w1", "i1"): [3]}  # 5..9 is w0's window


def test_the_session_config_carries_the_shared_memory_settings() -> None:
    import json

    from shared.bus.session import zenoh_config
    from shared.config import BusConfig

    shm = json.loads(zenoh_config(BusConfig(shm_pool_mib=4), [], []).get_json("transport/shared_memory"))
    assert shm["enabled"] is True and shm["transport_optimization"]["pool_size"] == 4 * 2**20
    off = json.loads(zenoh_config(BusConfig(shared_memory=False), [], []).get_json("transport/shared_memory"))
    assert off["enabled"] is False
    with pytest.raises(ValueError, match="shm_pool_mib"):
        BusConfig(shm_pool_mib=0)
