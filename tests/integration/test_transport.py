"""Transport over real Zenoh: acknowledged delivery, de-duplication, resend and drop, membership,
stale priority updates and prompt shutdown."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from services.learner.feed.feeder import MAX_HOLD_S
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.delivery import AckedSender
from shared.bus.liveness import LiveSet
from shared.bus.session import blocking_publisher, payload_bytes
from shared.config import RunConfig
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Ack,
    Empty,
    PriorityUpdate,
    RunSpec,
    SampleBatch,
    SampleRequest,
    decode_message,
)
from shared.protocol.transitions import PackedColumns
from shared.spec import run_spec
from tests.support.cluster import (
    TEST_INCARNATION,
    alive,
    client_session,
    make_episode,
    make_fragment,
    query_one,
    running,
    stats,
    wait_stat,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration


@dataclass
class Bus:
    cfg: RunConfig
    spec: RunSpec
    keys: Keys
    session: zenoh.Session


@pytest.fixture
def bus(make_cfg: Callable[..., RunConfig]) -> Iterator[Bus]:
    cfg = make_cfg()
    with client_session(cfg) as session:
        yield Bus(cfg, run_spec(cfg), Keys(cfg.run_id), session)


def _sender(b: Bus, name: str, **kw: Any) -> AckedSender:
    args = {"timeout_s": 1.0, "max_unacked": 16, "max_attempts": 5, **kw}
    return AckedSender(b.session, name, b.keys, **args)


def test_acked_sender_delivers_every_fragment(bus: Bus) -> None:
    n, rows = 60, 10
    with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
        sender = _sender(bus, "actor-a")
        stop = threading.Event()
        try:
            for _ in range(n):
                sender.wait_capacity(stop)
                seq = sender.next_seq()
                sender.send(
                    seq,
                    make_fragment(sender.sender_id, seq, rows=rows, incarnation=sender.incarnation).encode(),
                    bus.keys.shard_insert(0),
                )
                sender.poll()
            assert sender.flush(20.0), f"still in flight: {sender.in_flight}, counts {sender.counts}"
        finally:
            sender.close()
        c = sender.counts
        assert c["sent"] == n and c["acked"] == n, c
        assert c["dropped"] == 0 and c["rejected"] == 0 and c["bad_acks"] == 0, c
        data = wait_stat(
            bus.session,
            bus.keys,
            "replay",
            "0",
            lambda d: d["shard"]["size"] == n * rows,
            what="all rows stored",
        )
        # A resend (lost ack) shows up as a duplicate, never as a second copy.
        assert data["fragments_inserted"] == n
        assert data.get("fragments_decoded_slowly", 0) == 0  # the workers' form: the compiled path read all
        assert data["fragments_inserted"] + data.get("duplicates", 0) == n + c["resent"]


def test_acks_too_big_or_too_many_bytes_never_queue_and_the_real_ones_still_count(bus: Bus) -> None:
    """A peer floods a sender's ack key with 5 MiB payloads (over Ack.MAX_BYTES) and then 3 MiB ones: none
    of the first queues, the second are queued up to MAX_QUEUED_ACK_BYTES only, each refusal counted in
    bad_acks, and the shard's real acks still end the sender's resends (issue 36, class 9: on main the
    queue was bounded by count alone, 100,000 payloads of up to 128 MiB)."""
    limit, big = AckedSender.MAX_QUEUED_ACK_BYTES, 3 * 1024 * 1024
    with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
        sender = _sender(bus, "actor-flooded")
        pub = blocking_publisher(bus.session, sender.ack_key)
        try:
            for _ in range(4):
                pub.put(b"\x00" * (5 * 1024 * 1024))
            n_big = limit // big + 4
            for _ in range(n_big):
                pub.put(b"\x00" * big)
            wait_for(lambda: sender.counts["bad_acks"] >= 4 + 4, 10.0, what="the flood refused")
            assert sender._ack_bytes_in <= limit, sender._ack_bytes_in  # never more queued than the limit
            sender.poll()  # applies (refuses: not msgpack) what was queued, freeing its room
            refused = sender.counts["bad_acks"]
            assert refused == 4 + n_big, (refused, n_big)  # 4 too big, 4 with no room, the rest undecodable
            for _ in range(5):
                seq = sender.next_seq()
                frag = make_fragment(sender.sender_id, seq, rows=5, incarnation=sender.incarnation)
                sender.send(seq, frag.encode(), bus.keys.shard_insert(0))
            assert sender.flush(10.0), sender.counts
            assert sender.counts["acked"] == 5 and sender.counts["resent"] == 0, sender.counts
        finally:
            pub.undeclare()
            sender.close()


def test_duplicate_is_stored_once_and_acked(bus: Bus) -> None:
    acks: list[Ack] = []
    lock = threading.Lock()

    def on_ack(sample: Any) -> None:
        with lock:
            acks.append(decode_message(payload_bytes(sample), (Ack,)))

    sub = bus.session.declare_subscriber(bus.keys.ack("dup", TEST_INCARNATION), on_ack)
    pub = blocking_publisher(bus.session, bus.keys.shard_insert(0))
    try:
        with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
            payload = make_fragment("dup", 7, rows=12).encode()

            def n_acked() -> int:
                with lock:
                    return sum(a.accepted.count(7) for a in acks)

            pub.put(payload)
            wait_for(lambda: n_acked() >= 1, 10.0, what="first ack")
            pub.put(payload)  # the same sender and seq again, as after a lost ack
            wait_for(lambda: n_acked() >= 2, 10.0, what="ack of the duplicate")
            data = stats(bus.session, bus.keys, "replay", "0")
            assert data["duplicates"] == 1
            assert data["fragments_inserted"] == 1
            assert data["shard"]["size"] == 12
            with lock:
                assert all(not a.rejected for a in acks)
                assert all(a.receiver == "replay/0" for a in acks)
    finally:
        pub.undeclare()
        sub.undeclare()


def test_unserved_key_is_resent_and_held_while_no_receiver_answers(bus: Bus) -> None:
    """Nobody acknowledges anything (a partition, as the sender sees it): resends spend no attempt, so the
    message is never dropped for the network's absence."""
    sender = _sender(bus, "lonely", timeout_s=0.1, max_attempts=3)
    try:
        seq = sender.next_seq()
        sender.send(
            seq,
            make_fragment("lonely", seq, incarnation=sender.incarnation).encode(),
            bus.keys.shard_insert(1),
        )  # nobody serves shard 1
        wait_for(lambda: (sender.poll(), sender.counts["resent"] >= 6)[1], 5.0, what="6 resends")
        c = sender.counts
        assert c["dropped"] == 0 and c["held"] == c["resent"] and c["acked"] == 0, c
        assert sender.in_flight == 1
    finally:
        sender.close()


def test_unserved_key_is_dropped_after_its_attempts_while_another_receiver_answers(bus: Bus) -> None:
    """Acks from shard 0 show the network works: the message to shard 1, which nobody serves, uses up its
    attempts and is dropped (counted), while shard 0's is stored."""
    with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
        sender = _sender(bus, "lonely", timeout_s=0.1, max_attempts=3)
        try:
            lost = sender.next_seq()
            sender.send(lost, make_fragment("lonely", lost, incarnation=sender.incarnation).encode(),
                        bus.keys.shard_insert(1))  # fmt: skip

            def _send_one_to_shard_0() -> bool:
                seq = sender.next_seq()
                payload = make_fragment("lonely", seq, incarnation=sender.incarnation).encode()
                sender.send(seq, payload, bus.keys.shard_insert(0))
                sender.poll()
                return sender.counts["dropped"] == 1

            wait_for(_send_one_to_shard_0, 10.0, what="message dropped")
            assert sender.flush(5.0), sender.counts
        finally:
            sender.close()
        c = sender.counts
        assert c["acked"] == c["sent"] - 1 and c["dropped"] == 1, c
        assert c["resent"] - c["held"] == 2, c  # attempts 2 and 3 spent, then dropped
        assert sender.in_flight == 0


def test_resend_goes_to_the_rekeyed_live_shard(bus: Bus) -> None:
    with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
        sender = _sender(bus, "rekeyed", timeout_s=0.2, max_attempts=5)
        try:
            seq = sender.next_seq()
            sender.send(
                seq,
                make_fragment("rekeyed", seq, rows=5, incarnation=sender.incarnation).encode(),
                bus.keys.shard_insert(1),  # a shard that is not running
                rekey=lambda _old: bus.keys.shard_insert(0),
            )
            assert sender.flush(10.0), sender.counts
        finally:
            sender.close()
        c = sender.counts
        assert c["acked"] == 1 and c["resent"] >= 1 and c["moved"] >= 1 and c["dropped"] == 0, c
        wait_stat(
            bus.session, bus.keys, "replay", "0", lambda d: d["shard"]["size"] == 5, what="rekeyed rows"
        )


def test_a_message_with_no_live_receiver_is_held_and_sent_once_one_is_back(bus: Bus) -> None:
    """A partition (no shard live, as the worker's rekey sees it) spends no attempts: the message is held
    (resent, no attempt spent) for as long as it lasts, here 10 timeouts against 2 attempts, then
    delivered to the shard that is back."""
    reachable = threading.Event()
    sender = _sender(bus, "held", timeout_s=0.1, max_attempts=2)
    try:
        seq = sender.next_seq()
        payload = make_fragment("held", seq, rows=4, incarnation=sender.incarnation).encode()
        sender.send(seq, payload, bus.keys.shard_insert(0),
                    rekey=lambda key: key if reachable.is_set() else None)  # fmt: skip
        wait_for(lambda: (sender.poll(), sender.counts["held"] >= 10)[1], 10.0, what="10 holds")
        c = sender.counts
        assert c["dropped"] == 0 and c["resent"] == c["held"] and sender.in_flight == 1, c
        with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
            reachable.set()
            assert sender.flush(10.0), sender.counts
            wait_stat(bus.session, bus.keys, "replay", "0", lambda d: d["shard"]["size"] == 4, what="rows")
    finally:
        sender.close()
    c = sender.counts
    assert c["acked"] == 1 and c["dropped"] == 0, c


def _send_all(sender: AckedSender, key: str, n: int, rows: int) -> None:
    stop = threading.Event()
    for _ in range(n):
        sender.wait_capacity(stop)
        seq = sender.next_seq()
        sender.send(
            seq, make_fragment(sender.sender_id, seq, rows=rows, incarnation=sender.incarnation).encode(), key
        )
        sender.poll()
    assert sender.flush(20.0), sender.counts


def test_a_restarted_sender_is_stored_in_full(bus: Bus) -> None:
    """Issue 7: a worker restarts with seqs from 1; its new life is a new incarnation, never a duplicate."""
    with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
        lives = [_sender(bus, "actor.w0") for _ in range(2)]
        for life in lives:  # one after the other, the same sender id, the same seqs 1..40
            try:
                _send_all(life, bus.keys.shard_insert(0), 40, rows=5)
            finally:
                life.close()
        assert lives[0].incarnation != lives[1].incarnation
        data = wait_stat(
            bus.session,
            bus.keys,
            "replay",
            "0",
            lambda d: d["shard"]["size"] == 2 * 40 * 5,
            what="both lives",
        )
        # Every fragment of both lives stored once; a duplicate can only be a resend (a slow ack).
        assert data["fragments_inserted"] == 80, data
        assert data.get("duplicates", 0) <= sum(life.counts["resent"] for life in lives), data
        assert all(life.counts["acked"] == 40 and life.counts["bad_acks"] == 0 for life in lives)


def test_a_moved_message_stored_twice_is_counted(bus: Bus) -> None:
    """A resend moves to another shard only once the first is gone; were both to store it, the sender
    counts it (duplicate_stores), because the first receiver's late ack names a different receiver."""
    live = LiveSet(bus.session, bus.keys, "replay")
    token = bus.session.liveliness().declare_token(bus.keys.alive("replay", "1"))  # a shard that never acks
    got: list[bytes] = []
    sub = bus.session.declare_subscriber(bus.keys.shard_insert(1), lambda s: got.append(payload_bytes(s)))
    try:
        with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
            wait_for(lambda: live.members() == ["0", "1"], 10.0, what="both shards alive")

            def rekey(old: str) -> str:
                return old if "1" in live.members() else bus.keys.shard_insert(0)

            sender = _sender(bus, "mover", timeout_s=0.3, max_attempts=20)
            try:
                seq = sender.next_seq()
                payload = make_fragment("mover", seq, rows=3, incarnation=sender.incarnation).encode()
                sender.send(seq, payload, bus.keys.shard_insert(1), rekey=rekey)
                wait_for(lambda: (sender.poll(), len(got) >= 3)[1], 10.0, what="resends to the live shard 1")
                assert sender.counts["moved"] == 0  # shard 1 is alive: resends stay with it
                token.undeclare()
                token = None
                assert sender.flush(10.0), sender.counts
                assert sender.counts["moved"] == 1 and sender.counts["acked"] == 1
                # Shard 1 was slow, not gone: its ack arrives after shard 0 stored the message too.
                late = Ack(receiver="replay/1", incarnation=sender.incarnation, accepted=[seq]).encode()
                bus.session.put(sender.ack_key, late)
                wait_for(lambda: (sender.poll(), sender.counts["duplicate_stores"] == 1)[1], 5.0,
                         what="the double store counted")  # fmt: skip
            finally:
                sender.close()
    finally:
        sub.undeclare()
        live.close()
        if token is not None:
            token.undeclare()


def test_liveset_sees_a_shard_join_and_leave(bus: Bus) -> None:
    live = LiveSet(bus.session, bus.keys, "replay")
    try:
        assert live.members() == []
        shard0, shard1 = ReplayService(bus.cfg, bus.spec, 0), ReplayService(bus.cfg, bus.spec, 1)
        with running(bus.session, bus.cfg, [shard0]) as cluster:
            wait_for(lambda: live.members() == ["0"], 10.0, what="shard 0 joins")
            cluster.start(shard1)
            wait_for(lambda: live.members() == ["0", "1"], 10.0, what="shard 1 joins")
            cluster.stop(shard1)  # undeclares its token: a DELETE
            wait_for(lambda: live.members() == ["0"], 10.0, what="shard 1 leaves")
            assert not alive(bus.session, bus.keys, "replay", "1")
        wait_for(lambda: live.members() == [], 10.0, what="shard 0 leaves")
    finally:
        live.close()


def test_stale_priority_updates_are_ignored(bus: Bus) -> None:
    pub_ins = blocking_publisher(bus.session, bus.keys.shard_insert(0))
    pub_prio = blocking_publisher(bus.session, bus.keys.shard_priorities(0))
    try:
        with running(bus.session, bus.cfg, [ReplayService(bus.cfg, bus.spec, 0)]):
            pub_ins.put(make_fragment("prio", 1, rows=40).encode())
            wait_stat(bus.session, bus.keys, "replay", "0", lambda d: d["shard"]["size"] == 40, what="rows")
            batch = query_one(bus.session, bus.keys.shard_sample(0), SampleRequest(batch_size=16))
            assert isinstance(batch, SampleBatch), batch
            n = len(batch.indices)
            # Unique slots, so "applied" counts are exact.
            idx, first = np.unique(batch.indices, return_index=True)
            uids = batch.uids[first]
            k = len(idx)
            stale = PriorityUpdate(
                shard_id=0, indices=idx, uids=uids + 1_000_000, priorities=np.full(k, 50.0, dtype=np.float32)
            )
            pub_prio.put(stale.encode())
            data = wait_stat(
                bus.session,
                bus.keys,
                "replay",
                "0",
                lambda d: d.get("priorities_stale", 0) == k,
                what="stale",
            )
            assert data.get("priorities_applied", 0) == 0
            assert data["shard"]["max_priority"] < 50.0, "a stale update changed priorities"
            fresh = PriorityUpdate(
                shard_id=0, indices=idx, uids=uids, priorities=np.full(k, 2.0, dtype=np.float32)
            )
            pub_prio.put(fresh.encode())
            data = wait_stat(
                bus.session,
                bus.keys,
                "replay",
                "0",
                lambda d: d.get("priorities_applied", 0) == k,
                what="applied",
            )
            assert data["priorities_stale"] == k
            assert data.get("rejected", 0) == 0
            assert n >= k >= 1
    finally:
        pub_prio.undeclare()
        pub_ins.undeclare()


def test_episode_beyond_pool_capacity_is_refused_on_every_resend(make_cfg: Callable[..., RunConfig]) -> None:
    """An episode the pool cannot hold is rejected (not an internal error) and a resend is refused too."""
    cfg = make_cfg("pool.capacity_transitions=8")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session:
        sender = AckedSender(session, "big-ep", keys, timeout_s=0.3, max_unacked=4, max_attempts=3)
        token = session.liveliness().declare_token(keys.alive("worker", "big-ep"))  # a worker of the run
        try:
            with running(session, cfg, [PoolService(cfg, spec)]):
                for steps in (20, 20, 5):  # the second is the same episode under a new seq
                    seq = sender.next_seq()
                    sender.send(
                        seq,
                        make_episode("big-ep", seq, steps=steps, incarnation=sender.incarnation).encode(),
                        keys.pool_episodes,
                    )
                assert sender.flush(10.0), sender.counts
                data = stats(session, keys, "pool", "0")
        finally:
            token.undeclare()
            sender.close()
    assert sender.counts["rejected"] == 2 and sender.counts["acked"] == 1, sender.counts
    assert sender.counts["dropped"] == 0
    assert data["rejected.episode"] == 2 and not any(k.startswith("errors.") for k in data), data
    assert data["episodes"] == 1 and data["transitions"] == 5


def test_services_stop_within_5s(bus: Bus) -> None:
    services = [
        ReplayService(bus.cfg, bus.spec, 0),
        PoolService(bus.cfg, bus.spec),
        LearnerService(bus.cfg, bus.spec),
    ]
    with running(bus.session, bus.cfg, services) as cluster:
        for svc in services:
            t0 = time.monotonic()
            dt = cluster.stop(svc, timeout=5.0)
            assert dt < 5.0 and time.monotonic() - t0 < 5.0
            assert svc.session is None
            wait_for(
                lambda svc=svc: not alive(bus.session, bus.keys, svc.role, svc.instance),
                5.0,
                what=f"{svc.role} token gone",
            )
    assert (bus.cfg.run_dir / "summary.json").is_file()


def _fill_shard0(session: zenoh.Session, keys: Keys, fragments: int = 10) -> None:
    sender = AckedSender(session, "a", keys, timeout_s=1.0, max_unacked=16, max_attempts=5)
    try:
        for _ in range(fragments):
            seq = sender.next_seq()
            sender.send(seq, make_fragment("a", seq, rows=50, incarnation=sender.incarnation).encode(),
                        keys.shard_insert(0))  # fmt: skip
        assert sender.flush(20.0), sender.counts
    finally:
        sender.close()


@contextlib.contextmanager
def _learner_beside_a_rogue_shard1(
    cfg: RunConfig, answer: Callable[[zenoh.Query], None]
) -> Iterator[zenoh.Session]:
    """Shard 0 filled and a learner training on it, while `answer` serves shard 1's sample key (a peer
    that declares shard 1's token); yields the test's session."""
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]) as cluster:
        _fill_shard0(session, keys)
        liar = session.declare_queryable(keys.shard_sample(1), answer)
        token = session.liveliness().declare_token(keys.alive("replay", "1"))
        learner = cluster.start(LearnerService(cfg, spec))
        try:
            yield session
        finally:
            token.undeclare()
            cluster.stop(learner)
            liar.undeclare()


def test_the_learner_gives_up_queries_to_a_shard_that_left_and_trains_on(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A shard killed with sample queries pending never answers them. The learner frees their slots as
    soon as the shard's liveliness token goes, not at their (here 60 s) timeout, and trains on shard 0."""
    cfg = make_cfg("learner.learning_starts=200", "learner.train_batch_size=32",
                   "learner.sample_timeout_s=60", "learner.requests_in_flight=2")  # fmt: skip
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    held: list[Any] = []  # queries the silent shard keeps pending (a dropped Query would be answered)
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]) as cluster:
        _fill_shard0(session, keys)
        silent = session.declare_queryable(keys.shard_sample(1), held.append)
        token = session.liveliness().declare_token(keys.alive("replay", "1"))
        learner = cluster.start(LearnerService(cfg, spec))
        try:
            # Queries to the silent shard never end, so once two are held both slots are: training stalls.
            wait_for(lambda: len(held) >= 2, 30.0, what="two queries pending at the silent shard")

            def stalled_at() -> tuple[int] | None:  # a batch the trainer held already may still be trained
                before = stats(session, keys, "learner", "0")["updates"]
                time.sleep(0.5)
                return (before,) if stats(session, keys, "learner", "0")["updates"] == before else None

            (stalled,) = wait_for(stalled_at, 10.0, what="training to stall")
            token.undeclare()
            t0 = time.monotonic()
            wait_stat(session, keys, "learner", "0", lambda d: d["updates"] >= stalled + 20, 10.0,
                      what="training on shard 0 after shard 1 left")  # fmt: skip
            assert time.monotonic() - t0 < 10.0
            # The feeder's counters reach the learner's stats every 0.5 s.
            wait_stat(session, keys, "learner", "0", lambda d: d.get("sample_abandoned") == 2, 5.0)
            assert len(held) == 2
        finally:
            cluster.stop(learner)
            silent.undeclare()


def test_bad_sample_replies_are_counted_and_the_learner_trains_on(make_cfg: Callable[..., RunConfig]) -> None:
    """A shard answering garbage, a NaN batch, rows of another layout, more rows than asked for, a done of
    0.5 or an action of -2: each reply is refused by the learner's feeder and counted as
    `rejected.batch`; training goes on with the good shard."""
    cfg = make_cfg("learner.learning_starts=200", "learner.train_batch_size=32")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    width = 2 * spec.obs_dim + spec.act_dim + 3

    def batch(rows: int = 32, at: tuple[int, int] | None = None, value: float = np.nan,
              obs_dim: int = spec.obs_dim) -> bytes:  # fmt: skip
        block = np.zeros((rows, width), np.float32)
        if at is not None:  # one value changed: (row, column)
            block[at] = value
        good = SampleBatch(
            shard_id=1, indices=np.arange(rows), uids=np.arange(rows), weights=np.ones(rows, np.float32),
            source=np.zeros(rows, np.uint8), columns=PackedColumns(block, spec.obs_dim),
        )  # fmt: skip
        body = msgpack.unpackb(good.encode(), raw=False)
        body["b"]["columns"]["obs_dim"] = obs_dim  # a sender with another layout
        return msgpack.packb(body, use_bin_type=True)

    half_done, action_out = batch(at=(5, width - 2), value=0.5), batch(at=(1, spec.obs_dim), value=-2.0)
    bad = [
        b"\x00not msgpack",
        batch(at=(3, 0)),
        batch(obs_dim=spec.obs_dim + 1),
        batch(rows=40),
        half_done,
        action_out,
    ]
    served: list[int] = []

    def answer(q: zenoh.Query) -> None:
        q.reply(q.key_expr, bad[len(served) % len(bad)])
        served.append(1)
        q.drop()

    with _learner_beside_a_rogue_shard1(cfg, answer) as session:
        n_bad = len(bad)
        s = wait_stat(
            session,
            keys,
            "learner",
            "0",
            lambda d: d.get("rejected.batch", 0) >= n_bad and d["updates"] >= 50,
            30.0,
        )
        assert s["rejected"] == s["rejected.batch"] and s.get("errors.feed", 0) == 0, s
        assert s["rejected.batch"] <= len(served)


def test_one_shard_asking_to_wait_a_minute_holds_only_itself_and_not_for_long(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A peer answering on shard 1's sample key with Empty(retry_after_ms=60000) (the most the schema
    allows) holds sampling from shard 1 alone, for at most MAX_HOLD_S: the learner trains on shard 0
    throughout and asks shard 1 again within seconds. (On main one such reply held every shard for 60 s.)"""
    cfg = make_cfg("learner.learning_starts=200", "learner.train_batch_size=32")
    keys = Keys(cfg.run_id)
    served: list[float] = []
    wait_a_minute = Empty(reason="rate limited", retry_after_ms=60_000).encode()

    def answer(q: zenoh.Query) -> None:
        q.reply(q.key_expr, wait_a_minute)
        served.append(time.monotonic())
        q.drop()

    with _learner_beside_a_rogue_shard1(cfg, answer) as session:
        wait_for(lambda: len(served) >= 1, 30.0, what="the first query to shard 1")
        at_first = stats(session, keys, "learner", "0")["updates"]
        wait_stat(session, keys, "learner", "0", lambda d: d["updates"] >= at_first + 100, 15.0,
                  what="training on shard 0 while shard 1 asks to wait 60 s")  # fmt: skip

        # The queries in flight when the first Empty came out come in one burst; the next bursts
        # follow each hold's end (held, not spun on; nor held a minute).
        def bursts() -> list[float]:
            t = list(served)
            return [x for i, x in enumerate(t) if i == 0 or x - t[i - 1] > 0.2]

        wait_for(lambda: len(bursts()) >= 3, 15.0, what="shard 1 asked again after each capped hold")
        gaps = np.diff(bursts()[:3])
        assert (gaps >= MAX_HOLD_S * 0.9).all(), gaps
        s = wait_stat(session, keys, "learner", "0", lambda d: d.get("sample_hold_capped", 0) >= 2, 5.0)
        assert s["sample_rate_limited"] >= 2, s


def test_a_learner_whose_feeder_dies_stops_with_an_error(make_cfg: Callable[..., RunConfig]) -> None:
    """The feeder process is part of the learner: when it dies, the learner fails (a restartable crash,
    `der run` restarts it) instead of waiting for batches for good."""
    from services.learner.service import FeederDied

    cfg = make_cfg("learner.learning_starts=200", "learner.train_batch_size=32")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]) as cluster:
        _fill_shard0(session, keys)
        svc = LearnerService(cfg, spec)
        learner = cluster.start(svc)
        wait_stat(session, keys, "learner", "0", lambda d: d["updates"] >= 10, 30.0)
        os.kill(svc.feeder.proc.pid, signal.SIGKILL)
        wait_for(lambda: not alive(session, keys, "learner", "0"), 10.0, what="the learner gone")
        with pytest.raises(FeederDied, match="feeder process exited"):
            cluster.stop(learner)


def test_rate_control_defers_inserts_until_the_learner_samples(make_cfg: Callable[..., RunConfig]) -> None:
    """replay.samples_per_insert: an actor far ahead of the learner is slowed (its inserts deferred, not
    lost), a learner far ahead is refused for a moment; the ratio stays within the tolerance."""
    cfg = make_cfg("replay.num_shards=1", "replay.samples_per_insert=1.0", "replay.rate_tolerance=300",
                   "learner.learning_starts=100", "learner.train_batch_size=100",
                   "actor.sample_batch_size=50")  # fmt: skip
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    with client_session(cfg) as session, running(session, cfg, [ReplayService(cfg, spec, 0)]):
        # Two attempts only: a deferral must not spend one (each insert here is deferred several times).
        sender = AckedSender(session, "fast", keys, timeout_s=1.0, max_unacked=64, max_attempts=2)
        try:
            for _ in range(20):  # 1,000 rows: far beyond min_size 100 + tolerance 300
                seq = sender.next_seq()
                frag = make_fragment("fast", seq, rows=50, incarnation=sender.incarnation)
                sender.send(seq, frag.encode(), keys.shard_insert(0))
            wait_for(
                lambda: (sender.poll(), sender.counts["deferred"] > 0)[1], 10.0, what="a deferred insert"
            )
            assert stats(session, keys, "replay", "0")["shard"]["size"] <= 100 + 300 + 50
            assert sender.counts["acked"] < 20 and sender.counts["dropped"] == 0
            samples = 0
            while sender.in_flight:  # the learner's samples let the rest in, a little at a time
                reply = query_one(session, keys.shard_sample(0), SampleRequest(batch_size=100))
                samples += isinstance(reply, SampleBatch)
                sender.poll()
                time.sleep(0.02)
            assert sender.counts["acked"] == 20 and sender.counts["dropped"] == 0, sender.counts
            data = stats(session, keys, "replay", "0")
            assert data["shard"]["size"] == 1000 and data["inserts_deferred"] > 0
            rate = data["rate"]
            assert abs(1.0 * (rate["inserted"] - 100) - rate["sampled"]) <= 300
            # And the other way round: with nothing new inserted, sampling is refused past the tolerance.
            while isinstance(
                query_one(session, keys.shard_sample(0), SampleRequest(batch_size=100)), SampleBatch
            ):
                pass
            refused = query_one(session, keys.shard_sample(0), SampleRequest(batch_size=100))
            assert refused.retry_after_ms > 0 and "rate limited" in refused.reason
        finally:
            sender.close()


def test_a_burst_of_inserts_is_logged_once_and_acked_once_per_sender(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """The shard's batch handler: every fragment of a burst stored, one WAL write for the burst, then
    one Ack per sender incarnation listing all its seqs (a duplicate acked again, a bad one rejected)."""
    cfg = make_cfg()
    keys = Keys(cfg.run_id)
    inc_b = "00000000000000bb"
    with client_session(cfg) as session:
        got: dict[str, list[Ack]] = {"A": [], "B": []}
        subs = [
            session.declare_subscriber(
                keys.ack(name, inc), lambda s, n=name: got[n].append(decode_message(payload_bytes(s), (Ack,)))
            )
            for name, inc in (("A", TEST_INCARNATION), ("B", inc_b))
        ]
        svc = ReplayService(cfg, run_spec(cfg), 0)
        svc.open()
        try:
            time.sleep(0.5)  # the ack subscribers are known to the shard's session
            poisoned = make_fragment("A", 9, rows=3)
            poisoned.columns["obs"][0, 0] = np.nan
            bad = poisoned.encode()
            burst = [make_fragment("A", q).encode() for q in (1, 2, 3)] + [bad]
            burst += [make_fragment("B", q, incarnation=inc_b).encode() for q in (1, 2)]
            burst += [make_fragment("A", 2).encode()]  # a resend within the same burst
            # Valid, but not in the workers' form (the body's keys in reverse): decode_fragment reads it,
            # and its rows are stored after the others, in arrival order.
            b3 = make_fragment("B", 3, incarnation=inc_b, tag=7.0)
            env = msgpack.unpackb(b3.encode())
            env["b"] = dict(reversed(list(env["b"].items())))
            burst += [msgpack.packb(env, use_bin_type=True)]
            wal0 = svc.durable.dir.wal_bytes
            svc.on_insert_batch(burst)
            logged = svc.durable.dir.wal_bytes - wal0
            wait_for(lambda: len(got["A"]) == 2 and len(got["B"]) == 1, 5, what="the acks of the burst")
            time.sleep(0.2)  # and no more than those
        finally:
            svc.close()
            for s in subs:
                s.undeclare()
    rejections = [a for a in got["A"] if a.rejected]
    accepted = [a for a in got["A"] if a.accepted]
    assert len(rejections) == 1 and rejections[0].rejected[0][0] == 9 and not rejections[0].accepted
    assert len(accepted) == 1 and accepted[0].accepted == [1, 2, 3, 2]
    assert len(got["B"]) == 1 and got["B"][0].accepted == [1, 2, 3]
    assert svc.counters["fragments_inserted"] == 6 and svc.counters["duplicates"] == 1
    assert svc.counters["rejected.insert"] == 1 and svc.shard.size == 60
    assert svc.counters["fragments_decoded_slowly"] == 2  # the poisoned one and the reordered one
    rows = svc.shard.state_dict()[1]
    last = np.argsort(rows["slots"])[-10:]  # the ring's last 10 rows: B's third fragment
    assert np.array_equal(rows["col.reward"][last], b3.columns["reward"])
    # One frame (8-byte header, 1-byte tag) per stored fragment: not the bad one, not the resend.
    assert logged == sum(len(p) + 9 for p in burst[:3] + burst[4:6] + burst[7:])


def _catches_sigterm(pid: int) -> bool:
    """Whether process `pid` has a handler for SIGTERM (its SigCgt mask in /proc has bit 15 set)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTERM - 1) & 1)
    return False


def test_a_worker_process_stops_on_sigterm_while_it_waits_on_its_stop_event(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """With no shard alive a worker waits in stop.wait(); SIGTERM's handler sets that same stop flag, the
    one the actor gives it (services/actor/stop_flag.py). A multiprocessing Event set from the handler
    waited for its own waiter and never returned; the flag's set() is a store."""
    import multiprocessing as mp
    import os
    import signal

    from services.actor.stop_flag import StopFlag
    from services.actor.worker import worker_process_main

    cfg = make_cfg()
    ctx = mp.get_context("spawn")
    stop = StopFlag(ctx)
    proc = ctx.Process(
        target=worker_process_main, args=(cfg.model_dump_json(), "0", [0], stop, "WARNING", os.getpid())
    )
    proc.start()
    try:
        # Its SIGTERM handler installed (Linux: bit 15 of SigCgt in /proc/PID/status; on a loaded machine
        # the spawned interpreter's imports alone can take over 8 s), then a few seconds more: its
        # session open, waiting for a shard (there is none).
        wait_for(lambda: _catches_sigterm(proc.pid), timeout=90, what="the worker's SIGTERM handler")
        time.sleep(4.0)
        assert proc.is_alive()
        os.kill(proc.pid, signal.SIGTERM)
        proc.join(10.0)
        assert not proc.is_alive(), "the worker ignored SIGTERM"
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
            proc.join()
