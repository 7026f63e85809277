"""der run's stall warning: once per stall, only when env steps stop, robust to rows it cannot read."""

from __future__ import annotations

import pytest

from der.run.stall import StallWatch

pytestmark = pytest.mark.unit


def _row(t: float, steps: int, **kw: object) -> dict[str, object]:
    return {"time_s": t, "env_steps": steps, **kw}


def test_warns_once_per_stall_with_the_rate_counters() -> None:
    w = StallWatch(after_s=60)
    assert w.observe(_row(20, 1800)) is None
    assert w.observe(_row(40, 1800)) is None and w.observe(_row(60, 1800)) is None  # 40 s < 60 s
    msg = w.observe(_row(80, 1800, inserts_deferred=12, samples_refused=0, learner_updates=0))
    assert msg is not None and "no new env steps for 60 s" in msg and "1,800" in msg
    assert "inserts deferred by the shards 12" in msg and "learner updates 0" in msg
    assert w.observe(_row(100, 1800)) is None and w.stalls == 1  # said once
    assert w.observe(_row(120, 2000)) is None  # moving again
    assert w.observe(_row(200, 2000)) is not None and w.stalls == 2  # a second stall is reported


def test_a_slow_run_is_not_a_stall_and_bad_rows_are_skipped() -> None:
    w = StallWatch(after_s=60)
    for i in range(20):
        assert w.observe(_row(20.0 * i, 10 * i)) is None  # slow but moving
    for bad in ({}, {"time_s": "x", "env_steps": 5}, {"time_s": 1e9, "env_steps": True}, _row(1e9, None)):
        assert w.observe(bad) is None  # type: ignore[arg-type]
    msg = w.observe(_row(1000, 190))
    assert msg is not None and msg.endswith("waiting or gone; see the actor and replay logs")  # no counters
    with pytest.raises(ValueError, match="after_s"):
        StallWatch(after_s=0)
