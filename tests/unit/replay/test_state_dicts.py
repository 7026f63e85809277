"""state_dict / load_state_dict of the replay shard: exact round trips, clear refusals (the pool store's are
tests/unit/pool/test_store.py)."""

from __future__ import annotations

import numpy as np
import pytest

from services.replay.buffer import ReplayShard
from shared.protocol.transitions import empty_columns

pytestmark = pytest.mark.unit


def _shard(**kw) -> ReplayShard:
    args = dict(capacity=200, obs_dim=3, act_dim=2, demo_capacity=20, der_enabled=True, seed=4)
    return ReplayShard(**{**args, **kw})


def _cols(n: int, tag: float) -> dict[str, np.ndarray]:
    c = empty_columns(3, 2, n)
    c["reward"][:] = tag + np.arange(n)
    return c


def test_shard_state_round_trip_is_exact() -> None:
    a = _shard()
    a.load_human_demos([_cols(5, 0.0)])
    for i in range(9):
        a.add(_cols(23, 100.0 * i))  # wraps the agent ring
    a.add_demo_episode(_cols(7, 5000.0))
    s = a.sample(32)
    a.update_priorities(s["indices"], s["uids"], np.linspace(0, 4, 32))
    b = _shard(seed=123)
    b.load_state_dict(*a.state_dict())
    assert b.stats() == a.stats()
    assert b.priority_sum() == a.priority_sum()
    np.testing.assert_array_equal(b.uid, a.uid)
    np.testing.assert_array_equal(b._data["reward"], a._data["reward"])
    for _ in range(3):  # same RNG state, same tree: identical samples from here on
        np.testing.assert_array_equal(a.sample(16)["indices"], b.sample(16)["indices"])
    a.add(_cols(3, -1.0))
    b.add(_cols(3, -1.0))
    np.testing.assert_array_equal(a.uid, b.uid)


def test_an_empty_shard_round_trips() -> None:
    b = _shard()
    b.load_state_dict(*_shard().state_dict())
    assert b.size == 0


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"capacity": 300}, "capacity=200, this shard is configured with 300"),
        ({"obs_dim": 4}, "obs_dim=3"),
        ({"der_enabled": False, "demo_capacity": 0}, "der_enabled=True"),
        ({"alpha": 0.6}, "alpha=0.5"),
    ],
)
def test_a_state_from_another_configuration_is_refused(kw: dict, match: str) -> None:
    a = _shard()
    a.add(_cols(10, 0.0))
    with pytest.raises(ValueError, match=match):
        _shard(**kw).load_state_dict(*a.state_dict())


def test_damaged_shard_arrays_are_refused_by_name() -> None:
    a = _shard()
    a.add(_cols(10, 0.0))
    meta, arrays = a.state_dict()
    bad = {**arrays, "col.obs": arrays["col.obs"][:5]}
    with pytest.raises(ValueError, match="column 'obs'"):
        _shard().load_state_dict(meta, bad)
    bad = {**arrays, "slots": np.full(10, 999, dtype=np.int64)}
    with pytest.raises(ValueError, match="slots must be distinct"):
        _shard().load_state_dict(meta, bad)
    used = _shard()
    used.add(_cols(1, 0.0))
    with pytest.raises(ValueError, match="fresh shard"):
        used.load_state_dict(meta, arrays)
