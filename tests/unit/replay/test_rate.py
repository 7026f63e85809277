"""Samples-per-insert rate control: the ratio stays within the tolerance, and it never deadlocks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.replay.rate import RateLimiter

pytestmark = pytest.mark.unit


def test_inserts_wait_for_samples_and_samples_for_inserts() -> None:
    r = RateLimiter(2.0, tolerance=200, min_size=100, batch=64, fragment=50)
    assert r.try_insert(50) and r.try_insert(50)  # filling: never held back
    assert r.try_sample(64)  # at min_size the budget is the tolerance: 2 * 0 + 200 >= 64
    for _ in range(2):
        assert r.try_insert(50)  # diff = 2 * 100 - 64 = 136 <= 200
    assert not r.try_insert(50)  # 2 * 150 - 64 = 236 > 200: the actor must wait
    assert r.try_sample(64) and r.try_insert(50)  # a sample makes room
    assert r.deferred_inserts == 1
    while r.try_sample(64):
        pass
    assert r.refused_samples == 1  # the learner must wait for more data now
    assert abs(2.0 * (r.inserted - r.min_size) - r.sampled) <= r.tolerance


def test_a_tolerance_that_could_deadlock_is_refused() -> None:
    with pytest.raises(ValueError, match="must be >= train_batch_size"):
        RateLimiter(4.0, tolerance=100, min_size=0, batch=256, fragment=50)
    with pytest.raises(ValueError, match="samples_per_insert"):
        RateLimiter(0.0, tolerance=1000, min_size=0, batch=1, fragment=1)


@settings(max_examples=100)
@given(
    spi=st.floats(0.1, 32.0),
    slack=st.floats(1.0, 3.0),
    batch=st.integers(1, 512),
    fragment=st.integers(1, 200),
    min_size=st.integers(0, 2000),
    moves=st.lists(st.booleans(), min_size=1, max_size=400),
)
def test_never_deadlocked_and_always_within_tolerance(spi, slack, batch, fragment, min_size, moves) -> None:
    r = RateLimiter(spi, (batch + spi * fragment) * slack, min_size, batch, fragment)
    for want_insert in moves:
        # Whatever the two sides wanted, at least one of them can always go on.
        assert r.can_insert(fragment) or r.can_sample(batch)
        if want_insert:
            r.try_insert(fragment)
        else:
            r.try_sample(batch)
        if r.inserted >= min_size:
            assert -r.tolerance - 1e-6 <= spi * (r.inserted - min_size) - r.sampled <= r.tolerance + 1e-6


def test_state_round_trip() -> None:
    r = RateLimiter(1.0, tolerance=500, min_size=0, batch=100, fragment=50)
    r.try_insert(50)
    r.try_sample(100)
    again = RateLimiter(1.0, tolerance=500, min_size=0, batch=100, fragment=50)
    again.load_state(r.state())
    assert again.stats() == r.stats()


def _cluster_stalls(shards: int, learning_starts: int, start_at: bool, seed: int, steps: int = 4000) -> bool:
    """The startup across shards, as the services run it: `workers` actors with a window of 2 unacked
    fragments each send to shards picked at random (a deferred fragment is resent to the same shard); the
    learner starts once the shards' agent inserts sum to learning_starts and samples a random shard.
    True when nothing can move any more: every window is full of fragments their shards defer, and the
    learner has not started (or every shard refuses it)."""
    rng = np.random.default_rng(seed)
    spi, batch, frag, workers, window = 128.0, 256, 50, 2, 2
    tol = 2 * (batch + spi * frag)
    lims = [RateLimiter(spi, tol, learning_starts // shards, batch, frag,
                        start_at=learning_starts if start_at else None) for _ in range(shards)]  # fmt: skip
    pending: list[list[int]] = [[] for _ in range(workers)]  # the shard of each unacked fragment
    for _ in range(steps):
        moved = False
        for w in range(workers):
            while len(pending[w]) < window:
                pending[w].append(int(rng.integers(shards)))
            keep = [s for s in pending[w] if not lims[s].try_insert(frag)]  # the stored ones are acked
            moved |= len(keep) < len(pending[w])
            pending[w] = keep
        if sum(r.inserted for r in lims) >= learning_starts:
            for s in rng.permutation(shards):
                if lims[s].try_sample(batch):
                    moved = True
                    break
        if not moved:
            return True
    return False


@pytest.mark.parametrize("shards", [2, 3, 4])
def test_no_shard_defers_the_learner_out_of_starting(shards: int) -> None:
    # Without start_at a shard that the random picks favoured stops taking inserts at its part of
    # learning_starts plus tolerance / spi, and the sum can stall short of learning_starts: the actors
    # wait on it, the learner waits for the sum. Some seeds of these 40 stall that way; with start_at none.
    stalled = [_cluster_stalls(shards, 2000, start_at=False, seed=s) for s in range(40)]
    assert any(stalled), "the old rule was expected to stall in some seed: the test no longer shows the bug"
    assert not any(_cluster_stalls(shards, 2000, start_at=True, seed=s) for s in range(40))


def test_a_shard_that_took_more_than_its_part_owes_it_as_samples() -> None:
    r = RateLimiter(2.0, tolerance=200, min_size=100, batch=64, fragment=50, start_at=400)
    while r.try_insert(50):
        pass
    assert r.inserted == 400  # alone it reached learning_starts before holding anything back
    # The ratio is still counted from min_size: 2 * (400 - 100) = 600 samples are owed, less the tolerance.
    assert not r.try_insert(50)
    n = 0
    while not r.can_insert(50):
        assert r.try_sample(64)
        n += 64
    assert n == 512  # the next insert needs 2 * (450 - 100) - sampled <= 200: 500 samples, 8 batches
    assert r.stats()["start_at"] == 400
    with pytest.raises(ValueError, match="start_at"):
        RateLimiter(2.0, tolerance=200, min_size=100, batch=64, fragment=50, start_at=50)
