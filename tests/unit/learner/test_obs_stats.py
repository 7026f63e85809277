"""The learner's rule for which observation statistics reach its normaliser (services/learner/obs_stats.py),
against a naive mean/std of the rows that should have been folded in."""

import numpy as np
import pytest

from services.learner.obs_stats import ObsStats
from shared.normalize import batch_moments

pytestmark = pytest.mark.unit


def _episodes(rng, n, dim=3, length=50):
    return [rng.normal(loc=i, scale=1.0 + i, size=(length, dim)) for i in range(n)]


def _feed(stats, episodes):
    """Episodes arrive in order; offered with the env steps counted before each (as the learner does)."""
    steps, folded = 0, []
    for ep in episodes:
        folded.append(stats.take(steps, *batch_moments(ep)))
        steps += len(ep)
    return folded


def test_no_freeze_folds_every_summary():
    rng = np.random.default_rng(0)
    eps = _episodes(rng, 4)
    stats = ObsStats(3, clip=5.0, enabled=True, freeze_steps=None)
    assert _feed(stats, eps) == [True] * 4
    rows = np.concatenate(eps)
    np.testing.assert_allclose(stats.norm.mean, rows.mean(axis=0))
    np.testing.assert_allclose(stats.norm.var, rows.var(axis=0))
    assert stats.stats() == {"obs_norm_count": 200, "obs_norm_frozen_at": None}


def test_freeze_holds_the_statistics_of_the_steps_before_it():
    rng = np.random.default_rng(1)
    eps = _episodes(rng, 5)
    stats = ObsStats(3, clip=5.0, enabled=True, freeze_steps=120)
    # Offered at 0, 50, 100 (< 120: folded), then 150 and 200 (held).
    assert _feed(stats, eps) == [True, True, True, False, False]
    rows = np.concatenate(eps[:3])
    np.testing.assert_allclose(stats.norm.mean, rows.mean(axis=0))
    np.testing.assert_allclose(stats.norm.var, rows.var(axis=0))
    assert stats.stats() == {"obs_norm_count": 150, "obs_norm_frozen_at": 150}


def test_off_never_folds_and_never_reports_a_freeze():
    stats = ObsStats(3, clip=5.0, enabled=False, freeze_steps=100)
    assert _feed(stats, _episodes(np.random.default_rng(2), 3)) == [False] * 3
    assert stats.norm.count == 0 and stats.stats()["obs_norm_frozen_at"] is None
    np.testing.assert_array_equal(stats.norm.normalize(np.array([7.0, -1.0, 0.5])), [5.0, -1.0, 0.5])


@pytest.mark.parametrize("enabled,steps", [(True, 0), (True, 10_000), (False, 0)])
def test_a_bad_summary_is_refused_whether_or_not_it_would_be_folded(enabled, steps):
    stats = ObsStats(2, clip=5.0, enabled=enabled, freeze_steps=100)
    if enabled:
        stats.take(0, 10, [0.0, 1.0], [1.0, 1.0])
    before = (stats.norm.count, stats.norm.mean.copy(), stats.norm.m2.copy())
    with pytest.raises(ValueError, match="m2"):
        stats.take(steps, 5, [0.0, 0.0], [1.0, -1.0])
    with pytest.raises(ValueError, match="mean"):
        stats.take(steps, 5, [0.0, float("nan")], [1.0, 1.0])
    with pytest.raises(ValueError, match="count"):
        stats.take(steps, -3, [0.0, 0.0], [1.0, 1.0])
    assert stats.norm.count == before[0]
    np.testing.assert_array_equal(stats.norm.mean, before[1])
    np.testing.assert_array_equal(stats.norm.m2, before[2])


def test_a_resumed_normaliser_past_its_freeze_stays_held():
    stats = ObsStats(3, clip=5.0, enabled=True, freeze_steps=100)
    _feed(stats, _episodes(np.random.default_rng(3), 2))
    resumed = ObsStats(3, clip=5.0, enabled=True, freeze_steps=100)
    resumed.load(stats.norm.to_dict())
    assert resumed.dirty and resumed.norm.count == 100
    assert not resumed.take(100, *batch_moments(np.ones((50, 3))))
    assert resumed.norm.count == 100


def test_freeze_steps_must_be_positive():
    with pytest.raises(ValueError, match="freeze_steps"):
        ObsStats(3, clip=5.0, enabled=True, freeze_steps=0)
