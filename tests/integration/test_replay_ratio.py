"""learner.replay_ratio over real services (issue 9): the ratio of trained samples to env steps is held
whichever side is faster, by holding the worker back (deferred inserts) or the learner (refused samples).
"""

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

LEARNING_STARTS = 400


@pytest.mark.parametrize(
    ("ratio", "steps_per_s", "held_back"),
    [
        (192, None, "inserts_deferred"),  # 3 updates of 64 per step: an unpaced worker is far faster
        (8, 200.0, "samples_refused"),  # an eighth of an update per step: the learner is far faster
    ],
)
def test_the_replay_ratio_is_held_by_slowing_the_faster_side(make_cfg, ratio, steps_per_s, held_back):
    cfg = make_cfg(
        "env.id=Pendulum-v1", "env.success=return_threshold", "env.return_threshold=-400",
        "replay.structure=none", "replay.num_shards=1", f"learner.learning_starts={LEARNING_STARTS}",
        "learner.train_batch_size=64", f"learner.replay_ratio={ratio}", "actor.workers=1",
        f"actor.max_steps_per_s={'null' if steps_per_s is None else steps_per_s}",
        "actor.exploration_steps=200",
    )  # fmt: skip
    spec = run_spec(cfg)
    learner = LearnerService(cfg, spec)
    shard = ReplayService(cfg, spec, 0)
    services = [PoolService(cfg, spec), shard, learner, ActorService(cfg, spec, "0", use_threads=True)]
    with client_session(cfg) as session, running(session, cfg, services):
        wait_for(lambda: learner.env_steps >= 2400, timeout=300, what="2,400 env steps")  # slow on a busy CI
        rate = shard.rate.stats()
        env_steps, trained = learner.env_steps, learner.algo.samples_trained
    assert rate["samples_per_insert_target"] == ratio
    # The shard counts from min_size on; the tolerance (2 x (batch + ratio x fragment)) bounds the drift.
    tolerance = 2 * (64 + ratio * cfg.actor.sample_batch_size)
    assert abs(ratio * (rate["inserted"] - LEARNING_STARTS) - rate["sampled"]) <= tolerance, rate
    assert shard.counters[held_back] > 0, (held_back, dict(shard.counters))
    # The learner's own count of trained samples per env step agrees: it counts the env steps of whole
    # episodes (200 steps) as their metrics arrive, the shard the fragments it took. CI runs saw the
    # learner 300 steps ahead of the shard (a finished episode's last fragments still being resent) and
    # the shard 500 ahead of the learner (the running episode and a finished one's metrics in flight),
    # so three episodes of slack either way.
    lo = ratio * (env_steps - LEARNING_STARTS - 600) - tolerance
    hi = ratio * (env_steps + 600 - LEARNING_STARTS) + tolerance
    assert lo <= trained <= hi, (trained, env_steps, rate)
