"""SumTree against a naive numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from services.replay.sumtree import FANOUT, SumTree

pytestmark = pytest.mark.unit


def _naive_find(values: np.ndarray, prefix: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.cumsum(values), prefix, side="right")


# 1 to 5 levels; exact powers of FANOUT and one past them (a last block with one node).
@pytest.mark.parametrize("capacity", [1, 2, 3, 7, 8, 9, 64, 65, 100, 512, 513, 1000, 4097])
def test_total_values_min_and_prefix_match_reference(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    ref = np.zeros(capacity)
    for _ in range(50):
        idx = rng.integers(0, capacity, size=rng.integers(1, 20))
        val = rng.random(idx.size) * rng.choice([0.0, 1.0, 100.0], size=idx.size)
        tree.update(idx, val)
        for i, v in zip(idx, val, strict=True):  # sequential assignment: last duplicate wins
            ref[i] = v
        assert tree.total() == pytest.approx(ref.sum(), rel=1e-12, abs=1e-12)
        np.testing.assert_array_equal(tree.values(np.arange(capacity)), ref)
        positive = ref[ref > 0]
        assert tree.min() == (positive.min() if positive.size else np.inf)
        if ref.sum() > 0:
            # Interior points (away from boundaries, where rounding may legitimately differ).
            cums = np.cumsum(ref)
            prefix = rng.random(200) * ref.sum()
            near_edge = np.min(np.abs(prefix[:, None] - cums[None, :]), axis=1) < 1e-9 * ref.sum()
            got = tree.find_prefixsum(prefix)
            np.testing.assert_array_equal(got[~near_edge], _naive_find(ref, prefix[~near_edge]))
            assert (ref[got] > 0).all()


def test_duplicate_indices_last_wins() -> None:
    tree = SumTree(10)
    tree.update(np.array([3, 3, 5, 3]), np.array([1.0, 2.0, 4.0, 7.0]))
    assert tree.values(np.array([3, 5])).tolist() == [7.0, 4.0]
    assert tree.total() == 11.0
    assert tree.min() == 4.0


def test_prefix_never_hits_zero_leaf_at_edges() -> None:
    tree = SumTree(9)
    tree.update(np.array([0, 4, 5, 8]), np.array([0.1, 0.2, 0.3, 0.0]))
    total = tree.total()
    edges = np.array([0.0, -1.0, total, total * (1 + 1e-15), total + 10, np.nextafter(total, 0)])
    got = tree.find_prefixsum(edges)
    assert (tree.values(got) > 0).all()
    assert got[0] == 0 and got[1] == 0
    assert got[2] == 5 and got[4] == 5 and got[5] == 5
    # Exactly on an internal boundary: goes to the next leaf, like searchsorted(side="right").
    assert tree.find_prefixsum(np.array([0.1]))[0] == 4


def test_right_edge_with_trailing_zero_leaves_many_values() -> None:
    rng = np.random.default_rng(0)
    tree = SumTree(1000)
    vals = rng.random(1000) ** 4
    vals[900:] = 0.0
    tree.update(np.arange(1000), vals)
    prefix = np.full(1000, tree.total()) - rng.random(1000) * 1e-12
    got = tree.find_prefixsum(np.concatenate([prefix, [tree.total()]]))
    assert (vals[got] > 0).all()


def test_sampling_frequencies_match_values() -> None:
    rng = np.random.default_rng(1)
    values = np.array([0.0, 1.0, 2.0, 0.0, 3.0, 4.0, 0.5, 0.0])
    tree = SumTree(values.size)
    tree.update(np.arange(values.size), values)
    draws = 200_000
    got = tree.find_prefixsum(rng.random(draws) * tree.total())
    counts = np.bincount(got, minlength=values.size)
    expected = values / values.sum() * draws
    assert counts[values == 0].sum() == 0
    nz = values > 0
    chi2 = float((((counts - expected) ** 2)[nz] / expected[nz]).sum())
    assert chi2 < 25.0  # 4 degrees of freedom: p(chi2 > 25) ~ 5e-5


def test_empty_total_and_bad_inputs_raise() -> None:
    tree = SumTree(4)
    assert tree.total() == 0.0 and tree.min() == np.inf
    with pytest.raises(ValueError, match="total is 0"):
        tree.find_prefixsum(np.array([0.0]))
    with pytest.raises(ValueError, match=">= 0"):
        tree.update(np.array([0]), np.array([-1.0]))
    with pytest.raises(ValueError, match="finite"):
        tree.update(np.array([0]), np.array([np.nan]))
    with pytest.raises(ValueError, match="finite"):
        tree.update(np.array([0]), np.array([np.inf]))
    with pytest.raises(ValueError, match="outside"):
        tree.update(np.array([4]), np.array([1.0]))
    with pytest.raises(ValueError, match="2 values"):
        tree.update(np.array([0]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="positive integer"):
        SumTree(0)
    assert tree.total() == 0.0  # nothing applied by the failed calls


def test_min_recovers_after_zeroing() -> None:
    tree = SumTree(5)
    tree.update(np.arange(5), np.array([5.0, 1.0, 3.0, 2.0, 4.0]))
    assert tree.min() == 1.0
    tree.update(np.array([1]), np.array([0.0]))
    assert tree.min() == 2.0
    tree.update(np.arange(5), np.zeros(5))
    assert tree.min() == np.inf


def test_fill_sets_a_contiguous_run_and_validates() -> None:
    tree = SumTree(20)
    tree.update(np.arange(20), np.arange(20, dtype=np.float64))
    tree._fill(5, 12, 2.5)
    ref = np.arange(20, dtype=np.float64)
    ref[5:12] = 2.5
    np.testing.assert_array_equal(tree.values(np.arange(20)), ref)
    assert tree.total() == pytest.approx(ref.sum(), rel=1e-15) and tree.min() == 1.0
    tree._fill(0, 20, 0.0)
    assert tree.total() == 0.0 and tree.min() == np.inf
    for args in ((-1, 3, 1.0), (3, 21, 1.0), (5, 4, 1.0), (0, 1, -1.0), (0, 1, np.nan), (0, 1, np.inf)):
        with pytest.raises(ValueError):
            tree._fill(*args)
    assert tree.total() == 0.0


def test_wide_tree_layout() -> None:
    """Every level's rows are 64-byte aligned blocks of FANOUT sums then FANOUT minima."""
    tree = SumTree(FANOUT**3 + 1)
    assert tree._nodes.shape[1] == 2 * FANOUT and tree._nodes.ctypes.data % 64 == 0
    assert len(tree._level_row) == 5  # 513 leaves -> 65 -> 9 -> 2 -> 1
    tree.update(np.array([FANOUT**3]), np.array([4.0]))  # the lone leaf of the last block
    assert tree.total() == 4.0 and tree.min() == 4.0
    assert tree.find_prefixsum(np.array([0.0, 3.9, 4.0, -1.0])).tolist() == [FANOUT**3] * 4
