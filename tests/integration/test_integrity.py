"""debug.integrity over real Zenoh (issue 33): 30 worker threads send stamped rows through two shards,
and the learner checks every sampled row against the episode its stamp names; a fragment whose rows do
not fit their episode stops the run with the misfit named."""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from services.actor.worker import ActorWorker
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.session import blocking_publisher
from shared.config import INTEGRITY_STOP, RunConfig
from shared.nstep import nstep_episode
from shared.protocol.keys import Keys
from shared.protocol.messages import ExperienceFragment
from shared.protocol.stamps import episode_stamps, sender_key
from shared.spec import run_spec
from tests.support.cluster import TEST_INCARNATION, make_episode, running
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration

WORKERS = 30


@contextlib.contextmanager
def worker_threads(cfg: RunConfig, n: int) -> Iterator[list[ActorWorker]]:
    """n actor workers in threads of this process (one Zenoh session each), stopped on exit."""
    stop = threading.Event()
    workers = [ActorWorker(cfg, "0", i) for i in range(n)]
    threads = [threading.Thread(target=w.run, args=(stop,), daemon=True) for w in workers]
    for t in threads:
        t.start()
    try:
        yield workers
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=15)
        assert not any(t.is_alive() for t in threads), "a worker did not stop"


def _wait_learner(learner: LearnerService, budget_s: float) -> dict:
    summary = learner.run_dir / "summary.json"
    wait_for(
        lambda: learner.finished is not None and summary.is_file(),
        budget_s,
        "the learner to stop",
        interval=0.2,
    )
    time.sleep(0.5)  # the summary is written by the learner's finish(); let it land
    return json.loads(summary.read_text())


@pytest.mark.slow
def test_thirty_senders_rows_all_fit_their_episodes(make_cfg, client) -> None:
    cfg = make_cfg(
        "debug.integrity=true", f"actor.workers={WORKERS}", "actor.max_steps_per_s=10",
        "actor.exploration_steps=600", "learner.learning_starts=600", "learner.train_batch_size=64",
        "learner.min_iter_time_s=3", "stop.success_rate=null", "stop.env_steps=4500", "stop.time_s=120",
        "replay.structure=all_shots_all",
    )  # fmt: skip
    spec = run_spec(cfg)
    learner = LearnerService(cfg, spec)
    shards = [ReplayService(cfg, spec, k) for k in range(cfg.replay.num_shards)]
    services = [PoolService(cfg, spec), *shards, learner]
    with client(cfg) as session, running(session, cfg, services), worker_threads(cfg, WORKERS):
        summary = _wait_learner(learner, 150)
    counts = summary["counters"]
    assert summary["reason"].startswith("env step budget"), summary["reason"]
    assert counts.get("integrity_mismatches", 0) == 0
    assert counts["integrity_senders"] == WORKERS, counts  # every sender's rows were sampled and checked
    assert counts["integrity_checked"] > 5_000, counts
    assert counts["integrity_episodes"] >= WORKERS, counts  # every worker sent its episodes
    # Rows sampled while their episode still ran were held and checked when it came, none given up.
    assert counts["integrity_held"] > 0 and counts.get("integrity_unverified", 0) == 0, counts
    assert counts["integrity_unstamped"] > 0  # the human demos of the zones: never stamped


def test_a_row_that_is_not_its_episodes_stops_the_run_naming_the_column(make_cfg, client) -> None:
    cfg = make_cfg(
        "debug.integrity=true", "learner.learning_starts=20", "learner.train_batch_size=32",
        "learner.min_iter_time_s=1", "stop.success_rate=null", "stop.time_s=60", "replay.num_shards=1",
        "replay.structure=none",
    )  # fmt: skip
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    learner = LearnerService(cfg, spec)
    shard = ReplayService(cfg, spec, 0)
    rng = np.random.default_rng(0)
    ep = make_episode("t.w0", 0, steps=20, obs=rng.standard_normal((21, spec.obs_dim)).astype(np.float32),
                      reward=rng.standard_normal(20).astype(np.float32), terminated=False)  # fmt: skip
    cols = nstep_episode(ep.obs, ep.action, ep.reward, False, cfg.actor.n_step, cfg.actor.gamma)
    cols["next_obs"][7] = cols["next_obs"][12]  # row 7 leads to another step's state
    stamps = episode_stamps(sender_key("t.w0", TEST_INCARNATION), ep.episode_id, 0, 20)
    frag = ExperienceFragment(sender="t.w0", incarnation=TEST_INCARNATION, seq=1, worker=0, policy_version=1,
                              columns=cols, stamps=stamps)  # fmt: skip
    with client(cfg) as session, running(session, cfg, [shard, learner]):
        episodes, inserts = (
            blocking_publisher(session, k) for k in (keys.debug_episodes, keys.shard_insert(0))
        )
        inserts.put(frag.encode())

        def told() -> bool:  # the episode again until the run stops: the feeder's subscriber comes late
            episodes.put(ep.encode())
            return learner.finished is not None

        wait_for(told, 60, "the learner to stop", interval=0.5)
        summary = _wait_learner(learner, 10)
        episodes.undeclare()
        inserts.undeclare()
    assert summary["reason"].startswith(INTEGRITY_STOP), summary["reason"]
    assert "next_obs differ from step 7 of sender" in summary["reason"], summary["reason"]
