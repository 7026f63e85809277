"""RunningMeanStd and the worker accumulator against numpy over the concatenated data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.normalize import ObsStatsAccumulator, RunningMeanStd

pytestmark = pytest.mark.unit


def _chunks(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(loc=3.0, scale=[1.0, 10.0, 0.1], size=(n, 3)) for n in (1, 7, 50, 2, 300)]


def test_update_and_merge_equal_numpy_over_concatenation() -> None:
    chunks = _chunks()
    data = np.concatenate(chunks)
    by_update, by_merge = RunningMeanStd(3), RunningMeanStd(3)
    workers = [ObsStatsAccumulator(3) for _ in range(2)]
    for i, chunk in enumerate(chunks):
        by_update.update(chunk)
        for row in chunk:  # workers see one observation at a time
            workers[i % 2].add(row)
        if i % 2:
            by_merge.merge(*workers[0].take())
            by_merge.merge(*workers[1].take())
    for worker in workers:
        by_merge.merge(*worker.take())
    for rms in (by_update, by_merge):
        assert rms.count == len(data)
        np.testing.assert_allclose(rms.mean, np.mean(data, axis=0), rtol=1e-10)
        np.testing.assert_allclose(rms.var, np.var(data, axis=0), rtol=1e-9)


def test_take_resets_and_empty_take_is_a_no_op() -> None:
    acc = ObsStatsAccumulator(2)
    acc.add(np.array([[1.0, 2.0], [3.0, 4.0]]))
    count, mean, m2 = acc.take()
    assert count == 2
    np.testing.assert_allclose(mean, [2.0, 3.0])
    np.testing.assert_allclose(m2, [2.0, 2.0])
    assert acc.take()[0] == 0
    rms = RunningMeanStd(2)
    rms.update(np.array([[1.0, 1.0], [3.0, 5.0]]))
    rms.merge(*acc.take())
    assert rms.count == 2
    np.testing.assert_allclose(rms.mean, [2.0, 3.0])


def test_normalize_identity_before_data_and_clipping() -> None:
    rms = RunningMeanStd(2, clip=5.0)
    x = np.array([[0.5, -2.0], [7.0, -9.0]])
    np.testing.assert_allclose(rms.normalize(x), [[0.5, -2.0], [5.0, -5.0]], rtol=1e-6)
    rms.update(np.array([[0.0, 10.0], [2.0, 10.0]]))  # mean [1, 10], var [1, 0]
    out = rms.normalize(np.array([2.0, 10.0 + 1e-3]))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, [1.0, 5.0], rtol=1e-6)  # the zero-variance dim is clipped, not inf
    assert rms.normalize(np.zeros((4, 5, 2))).shape == (4, 5, 2)


def test_dict_round_trip_through_json() -> None:
    rms = RunningMeanStd(3, clip=4.0, eps=1e-6)
    for chunk in _chunks(1):
        rms.update(chunk)
    restored = RunningMeanStd.from_dict(json.loads(json.dumps(rms.to_dict())))
    assert (restored.dim, restored.clip, restored.eps, restored.count) == (3, 4.0, 1e-6, rms.count)
    np.testing.assert_array_equal(restored.mean, rms.mean)
    np.testing.assert_array_equal(restored.m2, rms.m2)
    x = np.random.default_rng(2).normal(size=(10, 3))
    np.testing.assert_array_equal(restored.normalize(x), rms.normalize(x))
    empty = RunningMeanStd.from_dict(RunningMeanStd(2).to_dict())
    assert empty.count == 0


def test_bad_input_names_the_field() -> None:
    rms = RunningMeanStd(3)
    with pytest.raises(ValueError, match="batch: expected shape"):
        rms.update(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="batch: contains non-finite"):
        rms.update(np.array([[0.0, np.inf, 0.0]]))
    with pytest.raises(ValueError, match="count:"):
        rms.merge(-1, np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="count:"):
        rms.merge(float("nan"), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="mean: expected shape"):
        rms.merge(2, np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="m2: contains non-finite"):
        rms.merge(2, np.zeros(3), np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="m2: sums of squared"):
        rms.merge(2, np.zeros(3), np.array([0.0, -1.0, 0.0]))
    with pytest.raises(ValueError, match="x: expected last axis"):
        rms.normalize(np.zeros(2))
    with pytest.raises(ValueError, match="mean: missing"):
        RunningMeanStd.from_dict({"dim": 3, "count": 0, "m2": [0, 0, 0]})
    with pytest.raises(ValueError, match="obs: expected shape"):
        ObsStatsAccumulator(3).add(np.zeros(2))
    assert rms.count == 0  # nothing above changed the statistics


def test_an_implausible_summary_is_refused_naming_the_field_and_the_limit_and_changes_nothing() -> None:
    from shared.normalize import OBS_MAX_ABS

    rms = RunningMeanStd(3)
    rms.update(np.array([[1.0, 2.0, 3.0], [3.0, 2.0, 1.0]]))
    before = (rms.count, rms.mean.copy(), rms.m2.copy())
    with pytest.raises(ValueError, match=r"mean\[1\]: 1e\+300 is beyond the plausible \+-1e\+06"):
        rms.merge(10, [0.0, 1e300, 0.0], [1.0, 1.0, 1.0])  # finite, and it overflowed m2 to inf before
    with pytest.raises(ValueError, match=r"m2\[2\]: a variance of .* is beyond the plausible 1e\+12"):
        rms.merge(2, [0.0, 0.0, 0.0], [0.0, 0.0, 4.0 * OBS_MAX_ABS**2])
    with pytest.raises(ValueError, match="a summary of 0 observations"):
        rms.merge(0, [1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    assert (
        rms.count == before[0] and np.array_equal(rms.mean, before[1]) and np.array_equal(rms.m2, before[2])
    )
    rms.merge(2, [OBS_MAX_ABS, 0.0, 0.0], [0.0, 0.0, 0.0])  # at the limit: plausible, folded in
    assert rms.count == 4 and np.all(np.isfinite(rms.std))


def test_a_merge_that_would_overflow_is_refused_and_the_statistics_stay_finite() -> None:
    # Plausible summaries cannot overflow now; the guard is for a state from before the bounds.
    rms = RunningMeanStd(1)
    rms.count, rms.mean, rms.m2 = 10, np.array([1e200]), np.array([1.0])
    with pytest.raises(ValueError, match="non-finite; refused"):
        rms.merge(10, [0.0], [1.0])  # delta^2 = 1e400: inf
    assert rms.m2[0] == 1.0 and rms.count == 10
    with pytest.raises(ValueError, match="count: 1e\\+16 is beyond"):
        rms.merge(10**16, [0.0], [0.0])
