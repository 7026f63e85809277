"""The learning signal over real Zenoh (issue 8, part 4): a rogue's weights of a huge version under a made-up
learner incarnation hold a worker at most a few syncs; episode metrics and pool episodes count only from
workers of the run (ids seen holding a worker liveliness token), and a genuine worker whose token is still
on its way loses nothing."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import zenoh

from services.actor.weights_follower import PATIENCE
from services.learner.metrics_gate import MEMBER_GRACE_S as LEARNER_GRACE_S
from services.learner.service import LearnerService
from services.pool.service import MEMBER_GRACE_S as POOL_GRACE_S
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.delivery import AckedSender
from shared.bus.session import blocking_publisher
from shared.config import RunConfig
from shared.nets import Actor, actor_state_to_bytes_dict
from shared.protocol.keys import Keys
from shared.protocol.messages import Weights
from shared.spec import run_spec
from tests.support.cluster import client_session, make_episode, make_metrics, running, stats, wait_stat
from tests.support.workers import worker_thread

pytestmark = pytest.mark.integration

HUGE = 2**62 - 1
FAKE_INCARNATION = "00000000000000ff"


def _rogue_weights(cfg: RunConfig) -> bytes:
    """Well-formed weights of the run's net (they pass every check), at version 2^62-1."""
    spec = run_spec(cfg)
    arrays = actor_state_to_bytes_dict(Actor(spec.obs_dim, spec.act_dim, tuple(cfg.learner.hidden)))
    return Weights(
        incarnation=FAKE_INCARNATION, version=HUGE, arrays=arrays, obs_count=3,
        obs_mean=np.zeros(spec.obs_dim), obs_m2=np.ones(spec.obs_dim), obs_clip=5.0,
    ).encode()  # fmt: skip


class Rogue:
    """Answers weights queries with one reply while `answering` is set; counts the queries answered."""

    def __init__(self, session: zenoh.Session, key: str, payload: bytes):
        self.payload, self.answering, self.served = payload, threading.Event(), 0
        self.answering.set()
        self.q = session.declare_queryable(key, self._answer)

    def _answer(self, q: zenoh.Query) -> None:
        with q:
            if self.answering.is_set():
                q.reply(q.key_expr, self.payload)
                self.served += 1


@pytest.mark.parametrize("rogue_after", ["goes quiet", "keeps answering"])
def test_a_rogues_huge_weights_version_does_not_keep_a_worker_from_the_learners_weights(
    make_cfg: Callable[..., RunConfig], rogue_after: str
) -> None:
    """The worker starts before the learner, so its first syncs hear only the rogue and it follows the
    rogue's made-up incarnation at version 2^62-1 ("higher number wins" then locked it out for good).
    Once the learner answers, the worker follows the learner within PATIENCE syncs, whether the rogue
    goes quiet or keeps sending the same reply beside it, and goes on taking its newer versions."""
    cfg = make_cfg(
        "learner.learning_starts=300", "learner.train_batch_size=32", "actor.weight_sync_steps=50",
        "actor.max_steps_per_s=400", "learner.publish_every_updates=20",
    )  # fmt: skip
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    services = [PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)]
    with client_session(cfg) as session, running(session, cfg, services) as cluster:
        rogue = Rogue(session, keys.weights, _rogue_weights(cfg))
        try:
            with worker_thread(cfg) as (worker, errors):
                wait_stat(session, keys, "worker", worker.sender_id, lambda d: d["weights_version"] == HUGE,
                          20.0, what="the worker took the rogue's weights")  # fmt: skip
                if rogue_after == "goes quiet":
                    rogue.answering.clear()
                learner = cluster.start(LearnerService(cfg, spec))

                def follows_the_learner(d: dict) -> bool:
                    return d["weights_incarnation"] == learner.incarnation and 0 < d["weights_version"] < HUGE

                w = wait_stat(session, keys, "worker", worker.sender_id, follows_the_learner, 30.0)
                assert w["weights_incarnation_switches"] == 1, w
                if rogue_after == "keeps answering":
                    assert w["rejected.weights_stale"] >= PATIENCE - 1, (
                        w
                    )  # the rogue's replays, while followed
                first = w["weights_version"]
                # ... and it keeps taking the learner's newer weights, the rogue's never again.
                w = wait_stat(session, keys, "worker", worker.sender_id,
                              lambda d: d["weights_version"] > first, 60.0)  # fmt: skip
                assert (
                    w["weights_incarnation"] == learner.incarnation and w["weights_incarnation_switches"] == 1
                )
                assert w["weights_version"] <= learner.version
                served = rogue.served
            assert not errors, errors
            assert served > (0 if rogue_after == "goes quiet" else PATIENCE), served
            cluster.stop(learner)
        finally:
            rogue.q.undeclare()


def test_metrics_of_a_worker_that_never_held_a_token_are_refused_and_not_counted(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """Successful EpisodeMetrics from a worker id no token was ever declared for: refused after the grace,
    counted (`rejected.metrics_unknown_worker`), and neither the episodes, the steps, the normaliser nor
    the success rate take them. A member's count, also one whose token arrives after its first metrics
    (held, then counted), and one whose token has gone since (it was seen)."""
    cfg = make_cfg()
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    learner = LearnerService(cfg, spec)
    with client_session(cfg) as session, running(session, cfg, [learner]):
        pub = blocking_publisher(session, keys.episode_metrics)
        member = session.liveliness().declare_token(keys.alive("worker", "m.w0"))
        gone = session.liveliness().declare_token(keys.alive("worker", "g.w1"))
        late: Any = None
        try:
            wait_stat(session, keys, "learner", "0", lambda d: d["workers"]["known"] == 2)
            gone.undeclare()  # a worker that has exited: its last metrics still count
            gone = None
            wait_stat(session, keys, "learner", "0", lambda d: d["workers"]["live"] == 1)
            before = stats(session, keys, "learner", "0")
            t0 = time.monotonic()
            for i in range(5):  # the rogue: successful episodes, in no worker's name
                pub.put(
                    make_metrics(
                        i, length=7, actor_id="rogue", success=True, obs_m2=np.full(13, 1e6)
                    ).encode()
                )
            for i in range(3):
                pub.put(make_metrics(i, length=3, actor_id="m").encode())
            pub.put(make_metrics(0, length=2, actor_id="g", worker=1).encode())
            pub.put(make_metrics(0, length=4, actor_id="late").encode())  # its token comes just after
            time.sleep(0.3)
            late = session.liveliness().declare_token(keys.alive("worker", "late.w0"))

            def five_refused(d: dict) -> bool:
                return d.get("rejected.metrics_unknown_worker", 0) == 5

            s = wait_stat(session, keys, "learner", "0", five_refused, LEARNER_GRACE_S + 10)
            assert time.monotonic() - t0 >= LEARNER_GRACE_S - 0.1  # not before the grace was over
            s = wait_stat(
                session, keys, "learner", "0", lambda d: d["env_steps"] == before["env_steps"] + 9 + 2 + 4
            )
            assert s["rejected"] == before.get("rejected", 0) + 5, s
            assert s["metrics_held"] >= 6 and s["metrics_held_now"] == 0, s  # the rogue's 5 and late's 1
            window = list(learner.iterations.window)  # what the success rate and stop rule will read
            assert len(window) == 5 and not any(success for _, _, success in window), window
            assert float(learner.obs.norm.m2.max()) < 1e5  # the rogue never reached the normaliser
        finally:
            pub.undeclare()
            for t in (member, gone, late):
                if t is not None:
                    t.undeclare()


def test_only_workers_of_the_run_fill_the_pool(make_cfg: Callable[..., RunConfig]) -> None:
    """A sender that never held a worker token: its episodes are deferred during the grace, then rejected
    naming `episode.sender` (`rejected.not_an_actor`), so it stops resending; a worker's are stored,
    also the first one of a worker whose token arrives after it."""
    cfg = make_cfg()
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session, running(session, cfg, [PoolService(cfg, spec)]):
        senders = {
            name: AckedSender(session, name, keys, timeout_s=0.5, max_unacked=16, max_attempts=4)
            for name in ("w.w0", "late.w0", "rogue.w0")
        }
        tokens = [session.liveliness().declare_token(keys.alive("worker", "w.w0"))]
        try:
            wait_stat(session, keys, "pool", "0", lambda d: d["workers"]["known"] == 1)
            t0 = time.monotonic()
            for name, s in senders.items():
                for _ in range(3):
                    seq = s.next_seq()
                    s.send(
                        seq, make_episode(name, seq, incarnation=s.incarnation).encode(), keys.pool_episodes
                    )
            time.sleep(0.5)
            tokens.append(session.liveliness().declare_token(keys.alive("worker", "late.w0")))
            for s in senders.values():
                assert s.flush(POOL_GRACE_S + 10.0), s.counts
            assert time.monotonic() - t0 >= POOL_GRACE_S - 0.1
            data = stats(session, keys, "pool", "0")
        finally:
            for t in tokens:
                t.undeclare()
            for s in senders.values():
                s.close()
    for name in ("w.w0", "late.w0"):
        c = senders[name].counts
        assert c["acked"] == 3 and c["rejected"] == c["dropped"] == 0, (name, c)
    assert senders["late.w0"].counts["deferred"] >= 1  # held back until its token was seen, not lost
    c = senders["rogue.w0"].counts
    assert c["rejected"] == 3 and c["acked"] == c["dropped"] == 0 and c["deferred"] >= 3, c
    assert data["episodes"] == 6 and data["rejected.not_an_actor"] >= 3, data
    assert data["senders"] == {
        f"w.w0/{senders['w.w0'].incarnation}": 3, f"late.w0/{senders['late.w0'].incarnation}": 3
    }, data["senders"]  # fmt: skip
