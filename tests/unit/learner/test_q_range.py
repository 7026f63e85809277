"""The range of Q the rewards allow (services/learner/q_range.py) against a naive fixed-point iteration, and
the watch that warns when a run's mean Q leaves it (issue 33)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.learner.q_range import MARGIN, QRangeWatch, out_of_range, q_bound
from shared.nstep import nstep_episode

pytestmark = pytest.mark.unit


def test_the_bound_is_max_abs_reward_over_one_minus_the_bootstrap_factor() -> None:
    reward = np.array([1.0, -3.0, 10.0, 0.5], np.float32)
    done = np.array([0.0, 0.0, 1.0, 0.0], np.float32)
    discount = np.array([0.9, 0.81, 0.9, 0.5], np.float32)
    rows = zip(reward, done, discount, strict=True)
    naive = max(abs(float(r)) / (1.0 - float(g) * (1.0 - float(d))) for r, d, g in rows)
    assert q_bound(reward, done, discount) == pytest.approx(naive)
    assert q_bound(np.zeros(0), np.zeros(0), np.zeros(0)) == 0.0
    assert q_bound(np.ones(2), np.zeros(2), np.ones(2)) == math.inf  # gamma 1 without an end: no bound


def test_no_q_of_the_data_leaves_the_bound() -> None:
    """Iterate Q <- R + c Q' on the n-step rows of random episodes (worst case: every next state takes the
    largest |Q|); the fixed point stays within q_bound, and max |r| / (1 - gamma) is no tighter."""
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(20):
        steps = int(rng.integers(1, 30))
        obs, act = np.zeros((steps + 1, 1), np.float32), np.zeros((steps, 1), np.float32)
        rew = rng.uniform(-2, 1, steps).astype(np.float32)
        rows.append(nstep_episode(obs, act, rew, bool(rng.random() < 0.5), 3, 0.95))
    r, done, discount = (np.concatenate([c[k] for c in rows]) for k in ("reward", "done", "discount"))
    c = discount * (1 - done)
    worst = 0.0
    for _ in range(2000):
        worst = float(np.max(np.abs(r) + c * worst))
    bound = q_bound(r, done, discount)
    assert worst <= bound + 1e-6
    assert bound <= 2.0 / (1 - 0.95) + 1e-6


def test_out_of_range_needs_both_numbers() -> None:
    assert out_of_range(20.0, 10.0) and out_of_range(-20.0, 10.0) and out_of_range(float("nan"), 10.0)
    assert not out_of_range(10.0 * MARGIN, 10.0)
    assert not out_of_range(20.0, "") and not out_of_range("", 10.0) and not out_of_range(20.0, math.inf)
    assert not out_of_range(True, 0.5)


def test_the_watch_warns_once_per_excursion_and_notes_the_return() -> None:
    watch = QRangeWatch()
    rows = [(5.0, 15.0), (30.0, 15.0), (900.0, 15.0), (8.0, 15.0), (8.0, 15.0), (-40.0, 15.0)]
    said = [watch.observe({"mean_q": q, "q_bound": b, "env_steps": i}) for i, (q, b) in enumerate(rows)]
    assert said[0] is None and "mean Q 30 at 1 env steps is outside" in said[1] and said[2] is None
    assert "back within" in said[3] and said[4] is None and "outside" in said[5]
    assert watch.excursions == 2 and watch.largest == 900.0
    assert watch.observe({"mean_q": "", "q_bound": 15.0}) is None
