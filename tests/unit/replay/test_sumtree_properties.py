"""Property-based: SumTree against a naive numpy reference under random interleavings of batched updates
(duplicates and zeros included) and contiguous fills; its searches never land on a zero leaf."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.replay.sumtree import FANOUT, SumTree

pytestmark = pytest.mark.unit

# Capacities across 1 to 4 levels of the 8-ary tree, with part-filled last blocks.
CAPACITIES = st.one_of(st.integers(1, 2 * FANOUT + 1), st.integers(FANOUT**2 - 2, FANOUT**3 + 3))
# Exact zeros half the time; otherwise anything from subnormals up to 1e6.
VALUES = st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1e6, allow_nan=False))


@st.composite
def _ops(draw, capacity: int):
    """A batch update (repeated indices likely: drawn from a few) or a contiguous fill of one value."""
    if draw(st.booleans()):
        hot = draw(st.lists(st.integers(0, capacity - 1), min_size=1, max_size=6))
        idx = draw(st.lists(st.one_of(st.sampled_from(hot), st.integers(0, capacity - 1)), max_size=40))
        return "update", idx, draw(st.lists(VALUES, min_size=len(idx), max_size=len(idx)))
    start = draw(st.integers(0, capacity))
    return "fill", start, draw(st.integers(start, capacity)), draw(VALUES)


def _check_against(tree: SumTree, ref: np.ndarray, rng: np.random.Generator) -> None:
    np.testing.assert_array_equal(tree.values(np.arange(ref.size)), ref)
    assert tree.total() == pytest.approx(ref.sum(), rel=1e-12, abs=0.0)
    positive = ref[ref > 0]
    assert tree.min() == (positive.min() if positive.size else np.inf)
    total = tree.total()
    if total <= 0:
        with pytest.raises(ValueError, match="total is 0"):
            tree.find_prefixsum(np.array([0.0]))
        return
    # Interior prefixes agree with searchsorted over the cumulative sum, away from the boundaries (where
    # the tree's and the sequential sums may round differently).
    cums = np.cumsum(ref)
    prefix = rng.random(64) * total
    near = np.min(np.abs(prefix[:, None] - cums[None, :]), axis=1) <= 1e-9 * total
    got = tree.find_prefixsum(prefix)
    np.testing.assert_array_equal(got[~near], np.searchsorted(cums, prefix[~near], side="right"))
    # No prefix at all, in range, on a boundary or outside [0, total), finds a zero leaf.
    edges = np.r_[prefix, cums, np.nextafter(cums, -np.inf), -1.0, 0.0, total, total * (1 + 1e-15), 2 * total]
    assert (ref[tree.find_prefixsum(edges)] > 0).all()
    # Nor does the shard's stratified sample, whose probabilities and float32 weights are the reference's.
    for n in (1, 7, 64):
        idx, prob, weight = tree._sample(rng.random(n), 0.4)
        assert (ref[idx] > 0).all()
        np.testing.assert_allclose(prob, ref[idx] / ref.sum(), rtol=1e-9)
        with np.errstate(over="ignore"):  # a subnormal minimum: the ratio overflows, the weight is 0
            expected = ((ref[idx] / positive.min()) ** -0.4).astype(np.float32)
        np.testing.assert_allclose(weight, expected, rtol=1e-6)


@settings(max_examples=60)
@given(data=st.data(), capacity=CAPACITIES, seed=st.integers(0, 2**32 - 1))
def test_interleaved_updates_match_naive_reference(data: st.DataObject, capacity: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    tree = SumTree(capacity)
    ref = np.zeros(capacity)
    for op in data.draw(st.lists(_ops(capacity), min_size=1, max_size=8)):
        if op[0] == "update":
            _, idx, val = op
            tree.update(np.array(idx, dtype=np.int64), np.array(val, dtype=np.float64))
            for i, v in zip(idx, val, strict=True):  # one at a time: the last duplicate wins
                ref[i] = v
        else:
            _, start, stop, v = op
            tree._fill(start, stop, v)
            ref[start:stop] = v
        _check_against(tree, ref, rng)


@settings(max_examples=30)
@given(
    capacity=CAPACITIES,
    updates=st.lists(st.tuples(st.integers(0, 10**6), VALUES), min_size=1, max_size=200),
)
def test_one_batch_equals_the_same_updates_one_by_one(capacity: int, updates: list) -> None:
    """Parents are recomputed from their children, so the path taken leaves no trace: a batch and its
    updates applied singly give bit-identical trees."""
    idx = np.array([i % capacity for i, _ in updates], dtype=np.int64)
    val = np.array([v for _, v in updates])
    batch, single = SumTree(capacity), SumTree(capacity)
    batch.update(idx, val)
    for i, v in zip(idx, val, strict=True):
        single.update(np.array([i]), np.array([v]))
    np.testing.assert_array_equal(batch._nodes, single._nodes)
