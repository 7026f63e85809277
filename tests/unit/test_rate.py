"""Samples-per-insert rate control: the ratio stays within the tolerance, and it never deadlocks."""

from __future__ import annotations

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


@settings(max_examples=100, deadline=None)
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
