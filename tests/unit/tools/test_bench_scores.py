"""bench/bench_learners.py's scoring (what docs/benchmarks.md's learner tables rest on), by hand."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from tests.support.paths import REPO

pytestmark = pytest.mark.unit

_PATH = REPO / "bench" / "bench_learners.py"
_spec = importlib.util.spec_from_file_location("bench_learners", _PATH)
bl = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bl)


def _episodes(rows: list[tuple[float, float, float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)  # (env steps at the end, seconds, return)


def test_score_at_steps_is_the_mean_of_episodes_ending_in_the_window() -> None:
    e = _episodes([(100, 1, 1.0), (250, 2, 3.0), (300, 3, 5.0), (301, 4, 100.0)])
    assert bl.score_at_steps(e, 300, 200) == 4.0  # (100, 300]: the returns 3 and 5
    assert bl.score_at_steps(e, 300, 250) == 3.0  # (50, 300]: 1, 3 and 5
    assert math.isnan(bl.score_at_steps(e, 90, 50))  # no episode ended in (40, 90]


def test_score_at_time_uses_the_last_fifth_and_a_finished_run_keeps_its_end() -> None:
    e = _episodes([(10, 1.0, 1.0), (20, 8.5, 2.0), (30, 9.0, 4.0), (40, 10.0, 6.0)])
    assert bl.score_at_time(e, 10.0) == 4.0  # (8, 10]: 2, 4 and 6
    assert bl.score_at_time(e, 50.0) == 4.0  # done at 10 s: scored on what it had reached
    assert bl.score_at_time(e, 9.0) == 3.0  # (7.2, 9]: 2 and 4


def test_mean_ci_is_the_student_t_interval() -> None:
    v = [1.0, 2.0, 4.0, 7.0, 11.0]
    mean, half = bl.mean_ci(v)
    sd = math.sqrt(sum((x - 5.0) ** 2 for x in v) / 4)
    assert mean == 5.0 and half == pytest.approx(2.776 * sd / math.sqrt(5))
    assert bl.mean_ci([3.0, float("nan")])[0] == 3.0 and math.isnan(bl.mean_ci([3.0])[1])


def test_late_collapse_compares_the_last_window_with_the_best_after_the_first_quarter() -> None:
    def run(window_returns: list[float]) -> np.ndarray:  # one episode ending in each 1,000-step window
        return _episodes([(1000 * (i + 1), i, r) for i, r in enumerate(window_returns)])

    rising = run([0, 10, 20, 30, 40, 50, 60, 70])
    assert not bl.late_collapse(rising, 1000, 8000, drop=5.0)
    dropped = run([0, 10, 20, 30, 90, 50, 60, 70])  # best 90 (5,000 steps), last 70
    assert bl.late_collapse(dropped, 1000, 8000, drop=20.0)
    assert not bl.late_collapse(dropped, 1000, 8000, drop=20.5)
    early = run([500, 10, 20, 30, 40, 50, 60, 70])  # the best is in the first quarter: not counted
    assert not bl.late_collapse(early, 1000, 8000, drop=5.0)


def test_return_scale_spans_the_median_first_window_to_the_best_window_of_any_run() -> None:
    def run(window_returns: list[float]) -> np.ndarray:
        return _episodes([(1000 * (i + 1), i, r) for i, r in enumerate(window_returns)])

    runs = [run([10, 50, 900, 1000]), run([8, 20, 30, 40]), run([12, 60, 70, 300])]
    # First windows 10, 8, 12 (median 10); the best window of any run 1,000.
    assert bl.return_scale(runs, 1000, 4000) == 990.0
    neg = [run([-1250, -600, -150]), run([-1150, -900, -400]), run([-1200, -1000, -700])]
    assert bl.return_scale(neg, 1000, 3000) == -150 - (-1200)
    # So on a 0..1,000 task a collapse is a drop of 20% of 990 from the best window.
    drop = bl.COLLAPSE_DROP * bl.return_scale(runs, 1000, 4000)
    assert bl.late_collapse(run([10, 50, 1000, 801]), 1000, 4000, drop)
    assert not bl.late_collapse(run([10, 50, 1000, 803]), 1000, 4000, drop)
