"""der run's health watch (der/run/health.py), fed stats as the services report them (issue 36, class 11)."""

from __future__ import annotations

import pytest

from der.run.health import HealthWatch

pytestmark = pytest.mark.unit

LEARNER_INC = "00000000000000aa"


def _learner(version: int, inc: str = LEARNER_INC) -> dict:
    return {"weights_incarnation": inc, "weights_version": version, "rejected": 0}


def _worker(version: int, age: float | None, refused: int = 0, uptime: float = 1000.0,
            inc: str = LEARNER_INC) -> dict:  # fmt: skip
    return {"weights_incarnation": inc, "weights_version": version, "weights_age_s": age,
            "rejected.weights": refused, "uptime_s": uptime}  # fmt: skip


def test_a_service_is_named_each_time_its_refusals_grow_by_the_threshold() -> None:
    watch = HealthWatch(weights_refused_s=None, rejected_warn=100)
    shard = {"rejected": 99, "rejected.insert": 99}
    assert watch.observe({"replay/0": shard}) == []
    shard = {"rejected": 130, "rejected.insert": 120, "rejected.priorities": 10, "rejected.sample": 0}
    [f] = watch.observe({"replay/0": shard})
    assert not f.fatal and f.text.startswith("replay/0 has refused 130 messages (rejected.insert 120, "
                                             "rejected.priorities 10)"), f.text  # fmt: skip
    assert watch.observe({"replay/0": {**shard, "rejected": 229}}) == []  # 99 more: not yet
    assert len(watch.observe({"replay/0": {**shard, "rejected": 230}})) == 1
    # A restarted service counts from 0 again: it is named once it has refused 100 in its new life.
    assert watch.observe({"replay/0": {"rejected": 50}}) == []
    assert len(watch.observe({"replay/0": {"rejected": 100}})) == 1


def test_workers_that_lag_or_wait_for_a_learner_that_does_not_publish_are_healthy() -> None:
    watch = HealthWatch(weights_refused_s=180, rejected_warn=100)
    # Behind by a few versions, weights taken seconds ago; and a learner that has not moved on for 10 min.
    assert watch.observe({"learner/0": _learner(40), "worker/0.w0": _worker(37, 12.0, refused=3)}) == []
    assert watch.observe({"learner/0": _learner(5), "worker/0.w0": _worker(5, 600.0)}) == []
    # Long without new weights but refusing none since it was last fine: not refusing (a rogue's stats
    # claiming a newer learner cannot stop the run by itself).
    assert watch.observe({"learner/0": _learner(9), "worker/0.w0": _worker(5, 600.0)}) == []


def test_every_worker_refusing_the_weights_for_the_limit_stops_the_run_one_alone_is_a_warning() -> None:
    watch = HealthWatch(weights_refused_s=180, rejected_warn=10**9)
    fine = {"learner/0": _learner(3), "worker/0.w0": _worker(3, 5.0), "worker/0.w1": _worker(3, 5.0)}
    assert watch.observe(fine) == []
    one = {**fine, "learner/0": _learner(8), "worker/0.w0": _worker(3, 200.0, refused=12)}
    [f] = watch.observe(one)
    assert not f.fatal and f.text.startswith(
        "worker/0.w0 has gone 200 s without taking the learner's weights"
    ), f
    assert watch.observe(one) == []  # said once, until it takes weights again
    both = {**one, "worker/0.w1": _worker(3, 190.0, refused=9)}
    [f] = watch.observe(both)
    assert f.fatal and "every worker (2) has gone 200 s" in f.text and "rejected.weights 21" in f.text, f
    # A worker that never took any weights counts from its start; under the limit, not yet.
    watch = HealthWatch(weights_refused_s=180, rejected_warn=10**9)
    young = {"learner/0": _learner(1), "worker/0.w0": _worker(0, None, refused=30, uptime=60.0, inc="")}
    assert watch.observe(young) == []
    old = {"learner/0": _learner(1), "worker/0.w0": _worker(0, None, refused=90, uptime=181.0, inc="")}
    assert watch.observe(old)[0].fatal
    # A poll in which some service answered twice (a peer in its name) never stops the run.
    assert HealthWatch(180, 10**9).observe(old, complete=False) == []
    assert HealthWatch(None, 10**9).observe(old) == []  # stop.weights_refused_s: null


def test_der_status_shows_what_each_service_refused_by_kind() -> None:
    from der.status import _stats_brief

    line = _stats_brief("worker", {"steps": 5, "rejected.weights": 7, "rejected.slots": 1, "rejected.x": 0})
    assert line.endswith("refused: weights 7, slots 1"), line
    assert "refused" not in _stats_brief("pool", {"episodes": 3, "rejected": 0})
