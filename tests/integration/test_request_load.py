"""Requests that cost a service work, over real Zenoh (issue 36, class 6): a flood of checkpoint queries
costs a shard one checkpoint per interval, written off its thread, while its inserts go on; the
learner's weights are served by a thread of their own, not between training steps. (The feeder's
per-shard hold is in test_transport.py: test_one_shard_asking_to_wait_a_minute_holds_only_itself...)"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from services.learner.service import LearnerService
from services.replay.service import ReplayService
from shared.bus.delivery import AckedSender
from shared.bus.session import payload_bytes
from shared.config import RunConfig
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    CheckpointInfo,
    CheckpointRequest,
    ErrorReply,
    Message,
    NotModified,
    Weights,
    WeightsRequest,
    decode_message,
)
from shared.service.durable import DurableService
from shared.spec import run_spec
from tests.support.cluster import client_session, make_fragment, query_one, running, stats
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration

FLOOD = 40  # checkpoint queries sent at once


def _ask_all(session: zenoh.Session, key: str, payload: bytes, n: int, timeout: float) -> list[Any]:
    """Send `n` queries at once; the list fills with each one's decoded reply (or its error bytes)."""
    got: list[Any] = []
    lock = threading.Lock()

    def on_reply(r: Any) -> None:
        body = payload_bytes(r.ok) if r.ok is not None else None
        msg = decode_message(body, tuple(Message.registry.values())) if body is not None else r.err
        with lock:
            got.append(msg)

    for _ in range(n):
        session.get(key, handler=zenoh.handlers.Callback(on_reply, lambda: None, indirect=False),
                    payload=payload, timeout=timeout)  # fmt: skip
    return got


def test_a_flood_of_checkpoint_queries_costs_one_checkpoint_per_interval_and_inserts_go_on(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """40 checkpoint queries at once: the shard writes at most two checkpoints for them (one now, one
    CHECKPOINT_QUERY_EVERY_S later for those that waited), refuses those past its waiting limit with
    'busy', answers every query, names each file relative to the run's directory, and acks every insert
    sent meanwhile. (On main each query wrote a checkpoint on the shard's thread, 40 in all, and replied
    with the host's absolute path.)"""
    cfg = make_cfg("replay.num_shards=1", "persist.checkpoint_every_s=1000")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    svc = ReplayService(cfg, spec, 0)
    every, waiting = DurableService.CHECKPOINT_QUERY_EVERY_S, DurableService.CHECKPOINT_QUERIES_WAITING
    with client_session(cfg) as session, running(session, cfg, [svc]):
        sender = AckedSender(session, "flood-test.w0", keys, timeout_s=2.0, max_unacked=64, max_attempts=10)
        try:
            for seq in range(1, 11):
                sender.send(seq, make_fragment("flood-test.w0", seq, 40, sender.incarnation).encode(),
                            keys.shard_insert(0))  # fmt: skip
            assert sender.flush(10.0), sender.counts
            t0 = time.monotonic()
            replies = _ask_all(session, keys.checkpoint("replay", "0"), CheckpointRequest().encode(), FLOOD,
                               timeout=every + 20.0)  # fmt: skip
            for seq in range(11, 31):  # inserts while the queries wait
                sender.send(seq, make_fragment("flood-test.w0", seq, 40, sender.incarnation).encode(),
                            keys.shard_insert(0))  # fmt: skip
            assert sender.flush(10.0), sender.counts
            wait_for(lambda: len(replies) == FLOOD, every + 20.0, what="an answer to every checkpoint query")
            took = time.monotonic() - t0
            infos = [r for r in replies if isinstance(r, CheckpointInfo)]
            busy = [r for r in replies if isinstance(r, ErrorReply) and r.reason.startswith("busy")]
            assert len(infos) + len(busy) == FLOOD, replies
            assert len(busy) >= FLOOD - 2 * waiting - 2, (len(infos), len(busy))
            gens = {i.generation for i in infos}
            assert 1 <= len(gens) <= 2, gens
            if len(gens) == 2:  # the second waited for its interval
                assert took >= every * 0.9, took
            for info in infos:
                assert not Path(info.path).is_absolute() and info.path.startswith("state/replay-0/"), info
            newest = max(infos, key=lambda i: i.generation)
            assert (cfg.run_dir / newest.path).is_file()
            s = stats(session, keys, "replay", "0")
            assert s["checkpoints_for_queries"] == len(gens) and s["persist"]["checkpoints_written"] == len(
                gens
            )
            assert s["shard"]["inserted"]["agent"] == 30 * 40
            assert not Path(s["persist"]["dir"]).is_absolute(), s["persist"]
        finally:
            sender.close()


def test_the_learners_weights_are_served_while_its_loop_does_not_run(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """A learner whose own thread is busy (here: its loop not running at all, only its session open)
    still answers weights queries: Weights to a newcomer, NotModified to a worker that has them, and an
    ErrorReply naming the field to a bad request, each counted. (On main they waited in its inbox for
    the training thread, and here were never answered.)"""
    cfg = make_cfg()
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    learner = LearnerService(cfg, spec)
    try:
        learner.open()
        with client_session(cfg) as session:
            w = query_one(session, keys.weights, WeightsRequest(), timeout=5.0)
            assert isinstance(w, Weights) and w.version == learner.version, w
            same = WeightsRequest(have_incarnation=w.incarnation, have_version=w.version)
            assert isinstance(query_one(session, keys.weights, same, timeout=5.0), NotModified)
            bad = query_one(session, keys.weights, b"\x00 not msgpack", timeout=5.0)
            assert isinstance(bad, ErrorReply) and bad.field == "payload", bad
            s = learner.stats()
            assert s["weights_requests"] == 2 and s["rejected.weights"] == 1 and s["rejected"] >= 1, s
    finally:
        learner.close()
