"""A rogue peer on the run's Zenoh network, security off (the loopback default): bogus liveliness tokens
and malformed stats, weights and episode replies are refused and counted, and the services go on
(issue 8, part 1). Malformed sample replies are in test_transport.py
(test_bad_sample_replies_are_counted_and_the_learner_trains_on).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.delivery import AckedSender
from shared.bus.liveness import LiveSet
from shared.config import RunConfig
from shared.nets import Actor, actor_state_to_bytes_dict
from shared.protocol.keys import Keys
from shared.protocol.messages import Ack, ExperienceFragment, Stats, Weights
from shared.protocol.wire import WIRE_VERSION
from shared.spec import run_spec
from tests.support.cluster import client_session, fragment_columns, running, stats, wait_stat
from tests.support.factories import episode_record
from tests.support.waiting import wait_for
from tests.support.workers import worker_thread

pytestmark = pytest.mark.integration


FAKE_INCARNATION = "0000000000000bad"  # a made-up learner incarnation


def _rogue_queryable(session: zenoh.Session, key: str, payloads: list[bytes]) -> tuple[Any, list[int]]:
    """Answers the queries on `key` with `payloads` in turn, one each (a query's replies on one key are
    consolidated to the latest, so one reply per query makes each reach the asker); returns the queryable
    and a list counting the queries."""
    served: list[int] = []

    def answer(q: zenoh.Query) -> None:
        q.reply(q.key_expr, payloads[len(served) % len(payloads)])
        served.append(1)
        q.drop()

    return session.declare_queryable(key, answer), served


def _stored(session: zenoh.Session, keys: Keys, cfg: RunConfig, sender_key: str) -> int:
    """Messages of one sender incarnation stored over the shards and the pool (their de-duplication)."""
    total = stats(session, keys, "pool", "0")["senders"].get(sender_key, 0)
    for k in range(cfg.replay.num_shards):
        total += stats(session, keys, "replay", str(k))["senders"].get(sender_key, 0)
    return total


def test_bogus_shard_tokens_are_refused_and_experience_still_reaches_the_shards(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """Tokens under alive/replay/ that are no shard of the run ("evil", past num_shards, "01", "-1") never
    become members: a worker's every acknowledged message is stored, the learner trains on, and both
    count what they refused. (On main before this, "evil" crashed the learner and every worker.)"""
    cfg = make_cfg("learner.learning_starts=300", "learner.train_batch_size=32", "actor.max_steps_per_s=400")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    bogus = ["evil", "7", "2", "01", "-1"]
    services = [PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)]
    with client_session(cfg) as session, running(session, cfg, services) as cluster:
        tokens = [session.liveliness().declare_token(f"{keys.base}/alive/replay/{b}") for b in bogus]
        live = LiveSet.shards(session, keys, cfg.replay.num_shards)
        try:
            wait_for(lambda: live.rejected >= len(bogus) and live.members() == ["0", "1"], 10.0,
                     what="the bogus tokens refused, the two shards members")  # fmt: skip
            learner = cluster.start(LearnerService(cfg, spec))
            with worker_thread(cfg) as (worker, errors):
                s = wait_stat(session, keys, "learner", "0", lambda d: d["updates"] >= 30, 60.0)
                assert s["rejected_liveliness"] >= len(bogus), s
                w = stats(session, keys, "worker", worker.sender_id)
                assert w["rejected_liveliness"] >= len(bogus) and w["sent"] > 0, w
            assert not errors, errors
            counts = worker.sender.counts
            assert counts["sent"] == counts["acked"] and counts["dropped"] == counts["rejected"] == 0, counts
            sender_key = f"{worker.sender_id}/{worker.sender.incarnation}"
            assert _stored(session, keys, cfg, sender_key) == counts["acked"]
            assert stats(session, keys, "learner", "0").get("errors.feed", 0) == 0
            cluster.stop(learner)
        finally:
            live.close()
            for t in tokens:
                t.undeclare()


def _shard_stats(size: int) -> dict:
    return {"shard": {"size": size, "zone_by_source": {"human_demo": 0, "pool_demo": 0, "agent": size}}}


def test_bad_stats_replies_are_refused_and_the_learner_trains_on(make_cfg: Callable[..., RunConfig]) -> None:
    """A peer answering the learner's stats queries on a shard's and the pool's keys with garbage, another
    kind, bad fields, an instance that is no shard, a shard's stats on another's key and a huge count: each
    reply is refused (`rejected.stats_reply`; tests/unit/shared/test_untrusted_input.py has each form) and
    every one reaches the learner, beside the real shard's (it asks for every reply: Zenoh's default
    consolidation keeps one reply per key, so a rogue's could hide the shard's), and the learner's view of
    replay sizes stays what the real shards said, so it trains on."""
    cfg = make_cfg("learner.learning_starts=200", "learner.train_batch_size=32")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    bad = [
        b"\x00garbage",
        Weights(
            incarnation=FAKE_INCARNATION,
            version=1,
            arrays={},
            obs_count=0,
            obs_mean=np.zeros(13),
            obs_m2=np.zeros(13),
            obs_clip=5.0,
        ).encode(),  # fmt: skip
        Stats(role="replay", instance="1", data={"shard": {"size": "lots"}}).encode(),
        Stats(role="replay", instance="1", data={"shard": {"size": 2**60}}).encode(),
        Stats(role="replay", instance="evil", data=_shard_stats(10**9)).encode(),
        Stats(role="replay", instance="0", data=_shard_stats(10**9)).encode(),  # on shard 1's key
        Stats(role="learner", instance="0", data={}).encode(),
    ]
    pool_bad = [Stats(role="pool", instance="0", data={"episodes": -5}).encode()]
    shards = [ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)]
    with client_session(cfg) as session, running(session, cfg, shards) as cluster:
        liar, served = _rogue_queryable(session, keys.stats("replay", "1"), bad)
        pool_liar, pool_served = _rogue_queryable(session, keys.stats("pool", "0"), pool_bad)
        sender = AckedSender(session, "filler", keys, timeout_s=2.0, max_unacked=64, max_attempts=10)
        try:
            for seq in range(1, 11):  # 10 x 40 rows into shard 0
                frag = ExperienceFragment(sender="filler", incarnation=sender.incarnation, seq=seq, worker=0,
                                          policy_version=0, columns=fragment_columns(40))  # fmt: skip
                sender.send(seq, frag.encode(), keys.shard_insert(0))
            assert sender.flush(10.0)
            learner = cluster.start(LearnerService(cfg, spec))
            s = wait_stat(
                session, keys, "learner", "0",
                lambda d: d.get("rejected.stats_reply", 0) >= len(bad) + len(pool_bad) and d["updates"] >= 30,
                60.0,
            )  # fmt: skip
            assert s.get("errors.stats_reply", 0) == 0, s
            assert served, "the rogue was never asked"
            # What the learner holds is what the real shards said (read from their objects: a stats query
            # of shard 1 here would get the rogue's replies too).
            real_sizes = [svc.shard.size for svc in shards]
            assert sorted(learner.cluster.shards) == [0, 1] and learner.cluster.pool == {}
            assert [learner.cluster.shards[k]["shard"]["size"] for k in (0, 1)] == real_sizes
            cluster.stop(learner)
            # Every rogue reply was refused by the learner, none consolidated away (at most the two of its
            # last poll may have been in flight as it stopped).
            answered, refused = len(served) + len(pool_served), learner.counters["rejected.stats_reply"]
            assert answered - 2 <= refused <= answered, (answered, refused)
        finally:
            sender.close()
            liar.undeclare()
            pool_liar.undeclare()


def _weights(**over: Any) -> bytes:
    fields: dict[str, Any] = dict(
        incarnation=FAKE_INCARNATION, version=10**6, arrays={"net.0.weight": np.zeros((3, 3), np.float32)},
        obs_count=5,
        obs_mean=np.zeros(13), obs_m2=np.ones(13), obs_clip=5.0,
    )  # fmt: skip
    fields.update(over)
    return Weights(**fields).encode()


def test_bad_weights_replies_are_refused_and_the_worker_keeps_the_learners(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A peer answering weights queries with garbage, parameters of another net, NaN, a normaliser of
    another shape, negative variances and versions out of range: the worker refuses each (counted in its
    stats), keeps acting, and takes only the learner's weights (its version never passes the learner's)."""
    cfg = make_cfg("learner.learning_starts=300", "learner.train_batch_size=32", "actor.weight_sync_steps=50",
                   "actor.max_steps_per_s=400", "learner.publish_every_updates=20")  # fmt: skip
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    real = actor_state_to_bytes_dict(Actor(spec.obs_dim, spec.act_dim, tuple(cfg.learner.hidden)))
    nan = {k: np.full_like(v, np.nan) for k, v in real.items()}
    bad = [
        b"\x93not weights",
        _weights(),  # parameters of another net
        _weights(arrays=nan),
        _weights(arrays=real, obs_mean=np.zeros(12)),
        _weights(arrays=real, obs_m2=-np.ones(13)),
        _weights(arrays=real, version=2**62),
        _weights(arrays=real, version=-3),
    ]
    services = [PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)]
    with client_session(cfg) as session, running(session, cfg, services) as cluster:
        liar, served = _rogue_queryable(session, keys.weights, bad)
        try:
            learner = cluster.start(LearnerService(cfg, spec))
            with worker_thread(cfg) as (worker, errors):

                def refused_all_took_some(d: dict) -> bool:
                    return d.get("rejected.weights", 0) >= len(bad) and d.get("weights_taken", 0) >= 2

                w = wait_stat(session, keys, "worker", worker.sender_id, refused_all_took_some, 60.0)
                assert 0 < w["weights_version"] <= learner.version, (w, learner.version)
                assert worker.policy.layers is not None
                assert all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in worker.policy.layers)
            assert not errors, errors
            assert served
            cluster.stop(learner)
        finally:
            liar.undeclare()


def test_bad_episode_replies_are_refused_and_the_shard_keeps_serving(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A peer answering a shard's DER refresh queries in the pool's place with garbage, actions out of
    range, observations of another shape and a NaN reward: the shard refuses each
    (`rejected.pool_reply`), its demo zone takes none of them, and it goes on storing experience."""
    cfg = make_cfg("der.refresh_interval=null", "der.refresh_interval_s=0.2")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    nan_reward = np.zeros(10, np.float32)
    nan_reward[3] = np.nan
    bad = [
        b"\xc1",
        episode_record(action=np.full((10, 6), 3.0, np.float32)),
        episode_record(obs=np.zeros((11, 12), np.float32)),
        episode_record(reward=nan_reward),
        msgpack.packb({"v": WIRE_VERSION, "k": "episode", "b": {"obs": 1}}, use_bin_type=True),
    ]
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]):
        liar, served = _rogue_queryable(session, keys.pool_sample, bad)
        sender = AckedSender(session, "filler", keys, timeout_s=2.0, max_unacked=64, max_attempts=10)
        try:
            wait_stat(
                session, keys, "replay", "0", lambda d: d.get("rejected.pool_reply", 0) >= 2 * len(bad), 20.0
            )
            for seq in range(1, 6):
                frag = ExperienceFragment(sender="filler", incarnation=sender.incarnation, seq=seq, worker=0,
                                          policy_version=0, columns=fragment_columns(20))  # fmt: skip
                sender.send(seq, frag.encode(), keys.shard_insert(0))
            assert sender.flush(10.0)
            s = stats(session, keys, "replay", "0")
            assert s["shard"]["zone_by_source"]["pool_demo"] == 0 and s.get("refreshes", 0) == 0, s
            assert s["senders"][f"filler/{sender.incarnation}"] == 5 and s.get("errors.pool_reply", 0) == 0, s
            assert served
        finally:
            sender.close()
            liar.undeclare()


def test_der_status_lists_only_what_der_declares_and_survives_bad_stats(
    make_cfg: Callable[..., RunConfig], capsys: pytest.CaptureFixture[str]
) -> None:
    """`der status` ignores (and notes) liveliness keys der never declares, and shows a bad stats reply as
    such instead of failing."""
    from der.cli import main as der_main

    cfg = make_cfg()
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]):
        tokens = [
            session.liveliness().declare_token(f"{keys.base}/alive/{k}") for k in ("nonrole/x", "replay/1")
        ]
        bad_shape = Stats(role="replay", instance="1", data={"shard": "big"}).encode()
        liar, _ = _rogue_queryable(session, keys.stats("replay", "1"), [b"\xc1", bad_shape])
        argv = ["status", "--hub", cfg.bus.hub, "--run-id", cfg.run_id, "--wait", "0.3"]
        try:
            for shown in ("bad stats reply", "size None"):  # the garbage reply, then the Stats of a bad shape
                assert der_main(argv) == 0
                out, err = capsys.readouterr()
                assert "ignored 1 liveliness key" in err, err
                lines = {ln.split()[1]: ln for ln in out.splitlines() if ln.startswith("  replay")}
                assert "size 0" in lines["0"] and shown in lines["1"], out
        finally:
            liar.undeclare()
            for t in tokens:
                t.undeclare()


def test_acks_from_a_service_a_message_was_not_sent_to_are_refused(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A peer acknowledging (or rejecting, or deferring) a worker's pending fragments in the name of a
    service they were not sent to: nothing changes (counted in `bad_acks`), the fragments are resent
    until their shard starts, and then every one is stored and acked. (An ack in the right service's
    name still passes with security off: that takes authenticated peers, issue 8 part 3.)"""
    cfg = make_cfg()
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session:
        sender = AckedSender(session, "a.w0", keys, timeout_s=0.3, max_unacked=64, max_attempts=100)
        rogue = session.declare_publisher(keys.ack("a.w0", sender.incarnation))
        try:
            seqs = [sender.next_seq() for _ in range(5)]
            for seq in seqs:
                frag = ExperienceFragment(sender="a.w0", incarnation=sender.incarnation, seq=seq, worker=0,
                                          policy_version=0, columns=fragment_columns(10))  # fmt: skip
                sender.send(seq, frag.encode(), keys.shard_insert(0))  # no shard 0 yet
            fakes = []
            for receiver in ("replay/1", "pool/0", "learner/0"):
                fakes.append(Ack(receiver=receiver, incarnation=sender.incarnation, accepted=seqs).encode())
                fakes.append(Ack(receiver=receiver, incarnation=sender.incarnation, accepted=[],
                                 rejected=[(s, "no") for s in seqs]).encode())  # fmt: skip

            def fake_and_count() -> bool:  # again until they arrive: a first put can be lost (zenoh#495)
                for f in fakes:
                    rogue.put(f)
                time.sleep(0.05)
                sender.poll()
                return sender.counts["bad_acks"] >= 30

            wait_for(fake_and_count, 10.0, what="the fake acks")
            assert sender.in_flight == 5 and sender.counts["acked"] == sender.counts["rejected"] == 0
            with running(session, cfg, [ReplayService(cfg, spec, 0)]):
                assert sender.flush(15.0), sender.counts
                assert stats(session, keys, "replay", "0")["senders"][f"a.w0/{sender.incarnation}"] == 5
            assert sender.counts["acked"] == 5 and sender.counts["dropped"] == 0, sender.counts
        finally:
            rogue.undeclare()
            sender.close()
