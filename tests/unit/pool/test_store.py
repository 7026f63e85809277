"""The success pool's store (services/pool/store.py): FIFO by episodes and bytes, and its state_dict /
load_state_dict round trip, with clear refusals."""

from __future__ import annotations

import pytest

from services.pool.store import EpisodeStore

pytestmark = pytest.mark.unit


def test_store_state_round_trip_and_byte_cap() -> None:
    a = EpisodeStore(10, 1000, seed=3, capacity_bytes=50)
    for i in range(8):
        a.add(bytes([i]) * 10, 5)
    assert len(a) == 5 and a.nbytes == 50 and a.evicted == 3  # the byte cap evicts the oldest
    a.sample()
    b = EpisodeStore(10, 1000, seed=0, capacity_bytes=50)
    b.load_state_dict(*a.state_dict())
    assert b.stats() == a.stats()
    assert [b.sample() for _ in range(5)] == [a.sample() for _ in range(5)]
    with pytest.raises(ValueError, match="capacity_bytes 50"):
        a.add(b"x" * 51, 1)


def test_store_state_with_a_wrong_blob_is_refused() -> None:
    a = EpisodeStore(10, 1000)
    a.add(b"abc", 1)
    meta, arrays = a.state_dict()
    with pytest.raises(ValueError, match="for a blob of 2 bytes"):
        EpisodeStore(10, 1000).load_state_dict(meta, {**arrays, "blob": arrays["blob"][:2]})
