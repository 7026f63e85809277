"""replay.prefetch: a shard samples the next batch and applies queued priority updates while idle.

The handlers run without a session here (no transport: a shard only opens one in run()); the shard's
data is added through its pure ReplayShard."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.replay.service import ReplayService
from shared.config import load_config
from shared.protocol.messages import PriorityUpdate, SampleBatch, SampleRequest, decode_message
from shared.spec import run_spec

pytestmark = pytest.mark.unit
B = 32


def _shard(tmp_path: Path, prefetch: bool) -> ReplayService:
    cfg = load_config(None, [
        f"out_dir={tmp_path}", "run_id=prefetch", "replay.num_shards=1", "replay.capacity_total=2000",
        "der.enabled=false", "persist.enabled=false", f"replay.prefetch={str(prefetch).lower()}",
    ])  # fmt: skip
    svc = ReplayService(cfg, run_spec(cfg), 0)
    rng = np.random.default_rng(3)
    o, a = svc.spec.obs_dim, svc.spec.act_dim
    n = 500
    f32 = np.float32
    svc.shard.add({
        "obs": rng.standard_normal((n, o), dtype=f32), "action": rng.uniform(-1, 1, (n, a)).astype(f32),
        "reward": rng.standard_normal(n, dtype=f32), "next_obs": rng.standard_normal((n, o), dtype=f32),
        "done": np.zeros(n, f32), "discount": np.full(n, 0.97, f32),
    })  # fmt: skip
    return svc


def _batch(svc: ReplayService, reply: object) -> SampleBatch:
    raw = reply if isinstance(reply, bytes) else reply.encode()  # type: ignore[attr-defined]
    msg = decode_message(raw, (SampleBatch,), svc.spec)
    assert isinstance(msg, SampleBatch)
    return msg


def _update(batch: SampleBatch, value: float) -> bytes:
    return PriorityUpdate(
        shard_id=0, indices=batch.indices, uids=batch.uids,
        priorities=np.full(len(batch.indices), value, np.float32),
    ).encode()  # fmt: skip


def test_a_prefetched_batch_is_what_sampling_on_request_would_have_served(tmp_path: Path) -> None:
    """Prefetch changes when a batch is sampled, not which one: the same draws, in the same order."""
    req = SampleRequest(batch_size=B).encode()
    on, off = _shard(tmp_path / "on", True), _shard(tmp_path / "off", False)
    served_on, served_off = [], []
    for _ in range(4):
        served_on.append(_batch(on, on.on_sample(req, None)))
        assert on.idle_work()  # the next batch, sampled and encoded
        assert not on.idle_work()  # nothing more to do
        served_off.append(_batch(off, off.on_sample(req, None)))
        assert not off.idle_work()
    for a, b in zip(served_on, served_off, strict=True):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.weights, b.weights)
        np.testing.assert_array_equal(a.columns.block, b.columns.block)
    assert on.counters["batches_prefetched"] == 3 and on.counters["batches_sampled"] == 4
    assert off.counters["batches_prefetched"] == 0 and off.counters["batches_sampled"] == 4


def test_a_batch_of_another_size_is_sampled_fresh(tmp_path: Path) -> None:
    svc = _shard(tmp_path, True)
    svc.on_sample(SampleRequest(batch_size=B).encode(), None)
    assert svc.idle_work()
    other = _batch(svc, svc.on_sample(SampleRequest(batch_size=B + 5).encode(), None))
    assert len(other.indices) == B + 5 and svc.counters["batches_prefetched"] == 0
    assert svc.idle_work()  # now prefetches that size
    again = svc.on_sample(SampleRequest(batch_size=B + 5).encode(), None)
    assert isinstance(again, bytes) and len(_batch(svc, again).indices) == B + 5


def test_priority_updates_wait_for_idle_time_and_bad_ones_are_rejected_then(tmp_path: Path) -> None:
    svc = _shard(tmp_path, True)
    batch = _batch(svc, svc.on_sample(SampleRequest(batch_size=B).encode(), None))
    total = svc.shard.priority_sum()
    bad = PriorityUpdate(
        shard_id=0, indices=np.full(B, 10**6, np.int64), uids=batch.uids, priorities=np.ones(B, np.float32)
    ).encode()  # an index past the shard: refused by the tree, after decoding
    svc.on_priorities(bad)
    svc.on_priorities(b"\x93not msgpack")  # decoded only when applied: rejected then
    svc.on_priorities(_update(batch, 50.0))
    assert svc.shard.priority_sum() == total and svc.counters["priorities_applied"] == 0  # queued
    assert svc.idle_work()  # applied now, in arrival order
    assert svc.counters["rejected.priorities"] == 2 and svc.counters["rejected"] == 2
    assert svc.counters["priorities_applied"] == len(set(batch.indices.tolist()))
    assert svc.shard.priority_sum() > total
    # then the idle shard prefetches
    assert svc.idle_work() and not svc.idle_work()


def test_stats_and_a_fresh_sample_see_every_queued_update(tmp_path: Path) -> None:
    svc = _shard(tmp_path, True)
    batch = _batch(svc, svc.on_sample(SampleRequest(batch_size=B).encode(), None))
    svc.on_priorities(_update(batch, 7.0))
    assert svc.stats()["priorities_applied"] > 0  # a stats query applies what was queued
    svc.on_priorities(_update(batch, 9.0))
    before = svc.shard.priority_sum()
    svc.on_sample(SampleRequest(batch_size=B + 1).encode(), None)  # not prefetched: applied first
    assert svc.shard.priority_sum() > before and not svc._pending_updates


def test_queued_updates_are_applied_once_there_are_many(tmp_path: Path) -> None:
    svc = _shard(tmp_path, True)
    batch = _batch(svc, svc.on_sample(SampleRequest(batch_size=B).encode(), None))
    for k in range(svc.MAX_PENDING_UPDATES):
        svc.on_priorities(_update(batch, 1.0 + k))
    assert not svc._pending_updates  # the 16th applied them all, idle or not
    assert svc.counters["priorities_applied"] > 0


def test_without_prefetch_updates_apply_on_arrival(tmp_path: Path) -> None:
    svc = _shard(tmp_path, False)
    batch = _batch(svc, svc.on_sample(SampleRequest(batch_size=B).encode(), None))
    svc.on_priorities(_update(batch, 50.0))
    assert svc.counters["priorities_applied"] > 0
    assert not svc.idle_work()
