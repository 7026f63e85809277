"""Any registered gymnasium env with Box spaces runs through the whole pipeline (issue 2, item 7):
Pendulum-v1 with the return-threshold success rule, and the PyBullet lap joint; all services
in-process over real Zenoh."""

from __future__ import annotations

import pytest

from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.spec import run_spec
from tests.support.cluster import client_session, running
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration


def _services(cfg, spec, use_threads: bool) -> tuple[LearnerService, list]:
    """The pool, two shards, the learner and a one-worker actor; the learner is also returned alone."""
    learner = LearnerService(cfg, spec)
    actor = ActorService(cfg, spec, "0", use_threads=use_threads)
    return learner, [
        PoolService(cfg, spec),
        ReplayService(cfg, spec, 0),
        ReplayService(cfg, spec, 1),
        learner,
        actor,
    ]


@pytest.mark.parametrize("obs_norm", ["on", "off", "frozen"])
def test_pendulum_trains_end_to_end(make_cfg, obs_norm):
    cfg = make_cfg(
        f"learner.obs_norm={str(obs_norm != 'off').lower()}",
        f"learner.obs_norm_freeze_steps={200 if obs_norm == 'frozen' else 'null'}",
        "env.id=Pendulum-v1",
        "env.success=return_threshold",
        "env.return_threshold=-400",
        "replay.structure=none",
        "replay.num_shards=2",
        "learner.learning_starts=400",
        "learner.train_batch_size=64",
        "actor.workers=1",
        "actor.exploration_steps=200",
    )
    spec = run_spec(cfg)
    assert (spec.obs_dim, spec.act_dim, spec.max_episode_steps) == (3, 1, 200)
    learner, services = _services(cfg, spec, use_threads=True)
    with client_session(cfg) as session, running(session, cfg, services):
        wait_for(lambda: learner.episodes >= 3 and learner.algo.updates >= 20, timeout=90, what="training")
    assert learner.env_steps >= 600  # three whole 200-step episodes
    assert learner.counters["rejected"] == 0
    assert all(s.counters["rejected"] == 0 for s in services[:3])
    assert learner.version > 1
    # The workers' observation statistics reach the normaliser only with learner.obs_norm on; off, it
    # stays the identity (count 0). Frozen at 200 env steps, only the first episode's (200 steps, and the
    # reset observation) reach it: the next ones arrive with 200 steps counted.
    norm = learner.obs.norm
    if obs_norm == "on":
        assert norm.count >= 600 and bool((norm.m2 > 0).all())
        assert learner.stats()["obs_norm_frozen_at"] is None
    elif obs_norm == "off":
        assert norm.count == 0 and list(norm.mean) == [0.0, 0.0, 0.0]
    else:
        assert 200 <= norm.count <= 201 and bool((norm.m2 > 0).all())
        assert learner.stats()["obs_norm_frozen_at"] == 200


def test_lap_joint_runs_through_the_services(make_cfg):
    """The PyBullet lap joint (fast preset) feeds the shards and the learner like any env."""
    cfg = make_cfg(
        "env.id=lap-joint",
        "replay.structure=none",
        "learner.learning_starts=400",
        "learner.train_batch_size=64",
        "actor.workers=1",
        "actor.exploration_steps=200",
    )
    spec = run_spec(cfg)
    assert (spec.obs_dim, spec.act_dim, spec.max_episode_steps) == (13, 6, 300)
    learner, services = _services(cfg, spec, use_threads=False)
    with client_session(cfg) as session, running(session, cfg, services):
        wait_for(lambda: learner.episodes >= 2 and learner.algo.updates >= 20, timeout=120, what="training")
    assert learner.env_steps >= 600
    assert all(s.counters["rejected"] == 0 for s in (*services[:3], learner))
