"""The learner's gate on EpisodeMetrics: only workers seen holding a token count (issue 8, part 4)."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.metrics_gate import MetricsGate, worker_id
from shared.bus.members import KnownMembers
from shared.protocol.keys import Keys
from shared.protocol.messages import EpisodeMetrics

pytestmark = pytest.mark.unit
KEYS = Keys("r")


def _metrics(actor_id: str = "a", worker: int = 0) -> EpisodeMetrics:
    return EpisodeMetrics(actor_id=actor_id, worker=worker, episode_id=0, episode_return=1.0, length=5,
                          success=True, policy_version=0, obs_count=0, obs_mean=np.zeros(3),
                          obs_m2=np.zeros(3))  # fmt: skip


def _gate(max_held: int = 1000) -> tuple[MetricsGate, KnownMembers]:
    workers = KnownMembers(KEYS, "worker")
    return MetricsGate(workers, grace_s=2.0, max_held=max_held), workers


def test_a_known_worker_counts_at_once() -> None:
    gate, workers = _gate()
    workers.on_sample(KEYS.alive("worker", "a.w0"), True)
    assert worker_id(_metrics()) == "a.w0"
    assert gate.offer(_metrics(), 0.0) == "count" and len(gate) == 0


def test_a_worker_whose_token_comes_late_is_held_then_counted() -> None:
    gate, workers = _gate()
    m = _metrics()
    assert gate.offer(m, 0.0) == "held" and len(gate) == 1
    assert gate.due(1.0) == ([], []) and len(gate) == 1  # still within its grace
    workers.on_sample(KEYS.alive("worker", "a.w0"), True)
    assert gate.due(1.5) == ([m], []) and len(gate) == 0


def test_a_worker_that_never_holds_a_token_is_refused_after_its_grace() -> None:
    gate, _ = _gate()
    assert gate.offer(_metrics("rogue"), 0.0) == "held"
    assert gate.offer(_metrics("rogue"), 1.0) == "held"
    assert gate.due(2.5) == ([], ["rogue.w0", "rogue.w0"])
    assert gate.offer(_metrics("rogue"), 3.0) == "refused"  # its grace is over: no more holding


def test_an_id_no_token_can_carry_and_a_full_gate_are_refused_at_once() -> None:
    gate, _ = _gate(max_held=2)
    assert gate.offer(_metrics("a/b"), 0.0) == "refused"
    assert gate.offer(_metrics("x" * 70), 0.0) == "refused"
    assert [gate.offer(_metrics(f"w{i}"), 0.0) for i in range(3)] == ["held", "held", "refused"]


def test_a_worker_that_left_still_counts() -> None:
    gate, workers = _gate()
    workers.on_sample(KEYS.alive("worker", "a.w0"), True)
    workers.on_sample(KEYS.alive("worker", "a.w0"), False)
    assert gate.offer(_metrics(), 0.0) == "count"
