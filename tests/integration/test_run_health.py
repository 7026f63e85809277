"""der run's health watch over real Zenoh (issue 36, class 11): its poller gathers every service's and
worker's stats in one query, and a run whose workers refuse every weights reply (here: an actor started
with other net sizes than the learner's, as a host with a stale config would be) is found to be unable
to learn, which `der run` stops on with exit 1 (on main this was in the workers' logs only)."""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from der.run.health import HealthWatch, StatsPoller
from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.replay.service import ReplayService
from shared.config import RunConfig
from shared.spec import run_spec
from tests.support.cluster import client_session, running
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration

LIMIT_S = 6.0  # stop.weights_refused_s of this test


def test_workers_refusing_every_weights_reply_are_found_and_the_run_is_declared_unable_to_learn(
    make_cfg: Callable[..., RunConfig],
) -> None:
    cfg = make_cfg("actor.workers=2", "learner.hidden=[64,64]", "actor.weight_sync_s=1",
                   "replay.num_shards=1")  # fmt: skip
    other = cfg.model_copy(deep=True)
    other.learner.hidden = [32, 32]  # the actor's config: its policy cannot load the learner's weights
    learner, actor = (
        LearnerService(cfg, run_spec(cfg)),
        ActorService(other, run_spec(other), "0", use_threads=True),
    )
    watch = HealthWatch(weights_refused_s=LIMIT_S, rejected_warn=10**9)
    findings: list = []
    shard = ReplayService(cfg, run_spec(cfg), 0)
    with client_session(cfg) as session, running(session, cfg, [shard, learner, actor]):
        poller = StatsPoller(session, cfg.run_id, cfg.bus.max_payload_bytes)
        seen: dict = {}

        def poll() -> bool:
            poller.ask()
            time.sleep(0.5)
            got = poller.take()  # None while the query is still open
            if got is not None:
                seen["stats"], complete = got
                assert complete, got
                findings.extend(watch.observe(*got))
            return any(f.fatal for f in findings)

        t0 = time.monotonic()
        try:
            wait_for(poll, 60.0, interval=1.0, what="the watch to find every worker refusing the weights")
        except AssertionError as e:
            raise AssertionError(f"{e}: {seen.get('stats')}, {findings}") from None
        took = time.monotonic() - t0
    stats = seen["stats"]
    assert {"learner/0", "replay/0", "actor/0", "worker/0.w0", "worker/0.w1"} <= set(stats), sorted(stats)
    assert all(stats[w]["rejected.weights"] > 0 and stats[w]["weights_age_s"] is None for w in ("worker/0.w0",
               "worker/0.w1")), stats  # fmt: skip
    fatal = [f for f in findings if f.fatal]
    assert "every worker (2)" in fatal[0].text and "can no longer learn" in fatal[0].text, fatal
    assert took < 60.0


def test_a_healthy_cluster_gives_no_finding(make_cfg: Callable[..., RunConfig]) -> None:
    """The same, with one config: the workers take the weights, nothing is said."""
    cfg = make_cfg("actor.workers=2", "actor.weight_sync_s=1", "replay.num_shards=1")
    learner, actor = (
        LearnerService(cfg, run_spec(cfg)),
        ActorService(cfg, run_spec(cfg), "0", use_threads=True),
    )
    watch = HealthWatch(weights_refused_s=LIMIT_S, rejected_warn=1)
    shard = ReplayService(cfg, run_spec(cfg), 0)
    with client_session(cfg) as session, running(session, cfg, [shard, learner, actor]):
        poller = StatsPoller(session, cfg.run_id, cfg.bus.max_payload_bytes)
        deadline = time.monotonic() + 3 * LIMIT_S
        polls = 0
        while time.monotonic() < deadline:
            poller.ask()
            time.sleep(1.0)
            got = poller.take()
            if got is not None:
                polls += 1
                assert watch.observe(*got) == [], got
    assert polls >= 5
