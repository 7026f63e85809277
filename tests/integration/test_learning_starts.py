"""learner.learning_starts counts agent env steps, never the demos in the zones (issue 10, fix 2): with
the zones already holding more human-demo transitions than learning_starts, the learner waits for the
actors' own transitions, so DER on and off (whose zones differ) start training at the same point."""

from __future__ import annotations

import time

import pytest

from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.spec import run_spec
from tests.support.cluster import client_session, running
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration

STARTS = 100


@pytest.mark.parametrize("der", [True, False])
def test_training_waits_for_agent_steps_not_demos(make_cfg, der):
    cfg = make_cfg(
        "replay.structure=all_shots_all",
        f"der.enabled={str(der).lower()}",
        f"learner.learning_starts={STARTS}",
        "learner.train_batch_size=32",
        "actor.workers=1",
        "actor.exploration_steps=50",
    )
    spec = run_spec(cfg)
    learner = LearnerService(cfg, spec)
    shards = [ReplayService(cfg, spec, k) for k in range(cfg.replay.num_shards)]
    with (
        client_session(cfg) as session,
        running(session, cfg, [PoolService(cfg, spec), *shards, learner]) as c,
    ):
        # The learner has seen both shards' stats: their zones hold the demos, no agent data yet.
        wait_for(lambda: len(learner.cluster.shards) == 2, timeout=20, what="the shards' stats")
        assert learner.replay_size() > STARTS  # more demo transitions than learning_starts
        assert learner.cluster.agent_inserted() == 0 and learner.agent_steps() == 0
        time.sleep(2.5)  # another stats poll and many ticks: still waiting
        assert not learner.training and learner.algo.updates == 0
        c.start(ActorService(cfg, spec, "0", use_threads=True))
        wait_for(lambda: learner.training, timeout=60, what="training to start")
        assert learner.agent_steps() >= STARTS
        wait_for(lambda: learner.algo.updates > 0, timeout=60, what="an update")
