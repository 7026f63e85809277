"""The learner feeder's pure parts: shared-memory slots and what it writes into them (no Zenoh: a Feeder
opens its session only in run())."""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from services.learner.feed.feeder import Feeder, FeedSlots
from services.learner.feed.records import pack_returned, unpack_ready
from shared.config import load_config
from shared.normalize import RunningMeanStd
from shared.protocol.messages import RunSpec, SampleBatch
from shared.protocol.transitions import PackedColumns, pack_columns, row_width
from shared.protocol.wire import WireError

pytestmark = pytest.mark.unit
OBS, ACT, B = 5, 2, 8


@pytest.fixture
def slots() -> Iterator[FeedSlots]:
    s = FeedSlots(3, B, OBS, ACT)
    try:
        yield s
    finally:
        s.close()


def _batch(rows: int, seed: int = 0, shard: int = 1) -> SampleBatch:
    rng = np.random.default_rng(seed)
    cols = {
        "obs": rng.normal(3.0, 2.0, (rows, OBS)), "action": rng.uniform(-1, 1, (rows, ACT)),
        "reward": rng.normal(size=rows), "next_obs": rng.normal(-1.0, 4.0, (rows, OBS)),
        "done": (rng.random(rows) < 0.3).astype(float), "discount": np.full(rows, 0.97),
    }  # fmt: skip
    return SampleBatch(
        shard_id=shard, indices=np.arange(rows, dtype=np.int64), uids=np.arange(rows, dtype=np.int64) + 100,
        weights=rng.uniform(0.1, 1, rows).astype(np.float32), source=np.zeros(rows, np.uint8),
        columns=pack_columns({k: v.astype(np.float32) for k, v in cols.items()}),
    )  # fmt: skip


def test_slots_do_not_overlap_and_an_attached_view_sees_the_same_memory(slots: FeedSlots) -> None:
    for k in range(slots.n):
        slots.rows(k, B)[:] = k + 1
        slots.weights(k, B)[:] = 10 * (k + 1)
        slots.td(k, B)[:] = 100 * (k + 1)
    other = FeedSlots(3, B, OBS, ACT, name=slots.name)
    try:
        for k in range(slots.n):
            assert (other.rows(k, B) == k + 1).all() and other.rows(k, B).shape == (B, row_width(OBS, ACT))
            assert (other.weights(k, B) == 10 * (k + 1)).all()
            assert (other.td(k, B) == 100 * (k + 1)).all()
    finally:
        other.close()
    with pytest.raises(IndexError, match="slot 3 not in"):
        slots.rows(3, B)


def test_attaching_to_a_block_too_small_for_the_slots_is_refused(slots: FeedSlots) -> None:
    with pytest.raises(ValueError, match="bytes <"):
        FeedSlots(4, B, OBS, ACT, name=slots.name)


class _Conn:
    """Collects what the feeder would send to the trainer."""

    def __init__(self) -> None:
        self.sent: list[tuple[Any, ...]] = []

    def send(self, msg: tuple[Any, ...]) -> None:
        self.sent.append(msg)


class _Ready:
    """Collects the ready records the feeder posts to the trainer, unpacked."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, int, int]] = []

    def put(self, *records: int) -> None:
        self.sent.extend(unpack_ready(r) for r in records)


def _feeder(slots: FeedSlots) -> tuple[Feeder, _Conn, _Ready]:
    cfg = load_config(None, [f"learner.train_batch_size={B}"])
    out, ready = _Conn(), _Ready()
    _, ctl = mp.Pipe(duplex=False)
    feeder = Feeder(cfg, RunSpec(obs_dim=OBS, act_dim=ACT), slots, out, ctl, 0, ready, None)  # type: ignore[arg-type]
    return feeder, out, ready


def test_a_batch_lands_in_its_slot_normalised_like_the_learners_normaliser(slots: FeedSlots) -> None:
    feeder, _, ready = _feeder(slots)
    norm = RunningMeanStd(OBS, clip=5.0)
    norm.update(np.random.default_rng(1).normal(2.0, 3.0, (500, OBS)))
    feeder.on_control(("norm", norm.mean.copy(), norm.std.copy(), norm.clip))
    msg = _batch(6)
    feeder.free.remove(2)  # as a query reserves its slot
    feeder._fill("1", 2, msg)
    assert ready.sent == [(2, 6, 1)]
    got = PackedColumns(slots.rows(2, 6), OBS)
    for key, want in msg.columns.items():
        if key in ("obs", "next_obs"):
            want = norm.normalize(want)
        np.testing.assert_array_equal(got[key], want, err_msg=key)
    np.testing.assert_array_equal(slots.weights(2, 6), msg.weights)
    # The trainer answers with |TD|: it goes out as the shard's priorities and the slot is free again.
    assert 2 in feeder.filled and 2 not in feeder.free
    feeder.on_returned(pack_returned(2, done=False))
    assert 2 not in feeder.filled and 2 in feeder.free


def test_a_batch_larger_than_requested_of_another_shard_or_a_second_one_per_query_is_refused(
    slots: FeedSlots,
) -> None:
    feeder, _, ready = _feeder(slots)
    with pytest.raises(WireError, match=f"9 rows > the {B} requested"):
        feeder._fill("0", 0, _batch(B + 1, shard=0))
    with pytest.raises(WireError, match="sample_batch.shard_id: 1 in a reply from shard 0"):
        feeder._fill("0", 0, _batch(4, shard=1))
    feeder._fill("0", 0, _batch(4, shard=0))
    with pytest.raises(WireError, match="a second batch"):
        feeder._fill("0", 0, _batch(4, seed=2, shard=0))
    negative = _batch(4, shard=0)
    negative.weights[1] = -0.5
    with pytest.raises(WireError, match="weights must be >= 0"):
        feeder._fill("0", 1, negative)
    assert [slot for slot, _, _ in ready.sent] == [0]


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Reply:
    """What the feeder reads of a Zenoh reply: `ok.payload.to_bytes()`."""

    def __init__(self, data: bytes) -> None:
        self.ok = type("Ok", (), {"payload": _Payload(data)})()


def test_a_slot_the_trainer_gave_back_before_its_query_ended_is_freed_once(slots: FeedSlots) -> None:
    """The reply fills the slot, the trainer trains on it and gives it back, and only then does the query's
    end arrive (a busy host): the slot must be free once, never handed to two queries at a time."""
    feeder, _, ready = _feeder(slots)
    slot = feeder.free.popleft()  # as _request reserves it for query 1
    feeder.pending[1] = feeder.reserved[1] = ("1", slot)
    feeder.on_reply((1, _Reply(_batch(4).encode())))
    assert ready.sent == [(slot, 4, 1)] and slot in feeder.filled
    feeder.on_returned(pack_returned(slot, done=False))  # the trainer was quick
    assert list(feeder.free).count(slot) == 1
    feeder.on_query_done(1)  # the query's end, late
    assert list(feeder.free).count(slot) == 1 and not feeder.pending and not feeder.reserved
    # A reply to a query whose slot is gone (a second one, or a late one) is ignored, not refused.
    feeder.on_reply((1, _Reply(_batch(4, seed=2).encode())))
    assert ready.sent == [(slot, 4, 1)] and feeder.counters["rejected.batch"] == 0
