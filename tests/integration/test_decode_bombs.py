"""Decompression bombs over real Zenoh (issue 36, class 2).

A 32 MiB payload of empty msgpack maps is well-formed msgpack that unpacks to about 2.3 GiB of Python
dicts. Sent to every queryable and subscriber of a shard, the pool and the learner (threads of this
process, at the default 64 MiB bus limit), each is refused before it is unpacked: the reply or the
counter names the payload's limit, the process's peak resident memory grows by little more than the
payload's own copies, and every service answers the next correct request."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh

from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.session import blocking_publisher
from shared.protocol.keys import Keys
from shared.protocol.messages import ErrorReply, SampleRequest, Weights, WeightsRequest
from shared.protocol.wire import WIRE_VERSION
from shared.spec import run_spec
from tests.support.cluster import (
    client_session,
    make_episode,
    make_fragment,
    new_cfg,
    query_one,
    running,
    stats,
    wait_stat,
)

pytestmark = pytest.mark.integration

BOMB_BYTES = 32 * 1024 * 1024
WORKER = "bomb-test.w0"


def bomb(kind: str, n: int = BOMB_BYTES) -> bytes:
    """An envelope of `kind` whose body's one key holds about n empty maps (n + a few bytes)."""
    head = msgpack.packb({"v": WIRE_VERSION, "k": kind})
    body = b"\x81" + msgpack.packb("x") + b"\xdd" + struct.pack(">I", n) + b"\x80" * n
    return bytes([head[0] + 1]) + head[1:] + msgpack.packb("b") + body


def peak_rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM in /proc/self/status")


def reset_peak_rss() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # Linux: VmHWM restarts from the current VmRSS


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, zenoh.Session, Keys]]:
    cfg = new_cfg(tmp_path_factory.mktemp("bombs"))
    assert cfg.bus.max_payload_bytes >= 2 * BOMB_BYTES  # the default limit: the bombs pass the size check
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    with client_session(cfg) as session:
        token = session.liveliness().declare_token(keys.alive("worker", WORKER))
        try:
            with running(
                session, cfg, [ReplayService(cfg, spec, 0), PoolService(cfg, spec), LearnerService(cfg, spec)]
            ):
                wait_stat(session, keys, "pool", "0", lambda d: d["workers"]["known"] == 1)
                yield cfg, session, keys
        finally:
            token.undeclare()


QUERIES = {
    # name: (key, role, instance, counter tag)
    "shard_stats": (lambda k: k.stats("replay", "0"), "replay", "0", "stats"),
    "pool_stats": (lambda k: k.stats("pool", "0"), "pool", "0", "stats"),
    "learner_stats": (lambda k: k.stats("learner", "0"), "learner", "0", "stats"),
    "shard_sample": (lambda k: k.shard_sample(0), "replay", "0", "sample"),
    "pool_sample": (lambda k: k.pool_sample, "pool", "0", "sample"),
    "weights": (lambda k: k.weights, "learner", "0", "weights"),
    "shard_checkpoint": (lambda k: k.checkpoint("replay", "0"), "replay", "0", "checkpoint"),
}


@pytest.mark.parametrize("name", list(QUERIES))
def test_a_bomb_query_is_refused_before_it_is_unpacked(cluster: Any, name: str) -> None:
    cfg, session, keys = cluster
    key_of, role, instance, tag = QUERIES[name]
    kind = {"stats": "stats_request", "sample": "sample_request", "weights": "weights_request"}.get(tag, "x")
    payload = bomb(kind)
    before = stats(session, keys, role, instance)
    reset_peak_rss()
    start = peak_rss_mib()
    reply = query_one(session, key_of(keys), payload, timeout=30.0)
    grown = peak_rss_mib() - start
    # The payload is copied a few times on its way (Zenoh's buffers, bytes); unpacked it would be 2.3 GiB.
    assert grown < 8 * BOMB_BYTES / 2**20, (
        f"peak RSS grew {grown:.0f} MiB for a {BOMB_BYTES >> 20} MiB payload"
    )
    assert isinstance(reply, ErrorReply), reply
    assert reply.field == "payload", reply
    assert "exceeds the limit of 65536 bytes" in reply.reason, reply.reason
    after = stats(session, keys, role, instance)
    assert after["rejected"] == before.get("rejected", 0) + 1
    assert after[f"rejected.{tag}"] == before.get(f"rejected.{tag}", 0) + 1
    # ... and the service answers the next correct request.
    if tag == "weights":
        assert isinstance(
            query_one(session, keys.weights, WeightsRequest(), timeout=10.0), (Weights, type(reply))
        )
    if tag == "sample" and role == "replay":
        got = query_one(session, keys.shard_sample(0), SampleRequest(batch_size=1), timeout=10.0)
        assert not isinstance(got, ErrorReply) or got.field != "payload"


PUBLISHED = {
    # name: (key, kind, role)
    "insert": (lambda k: k.shard_insert(0), "experience", "replay"),
    "episodes": (lambda k: k.pool_episodes, "episode", "pool"),
    "metrics": (lambda k: k.episode_metrics, "episode_metrics", "learner"),
}


@pytest.mark.parametrize("name", list(PUBLISHED))
def test_a_bomb_message_is_refused_counted_and_the_next_one_stored(cluster: Any, name: str) -> None:
    cfg, session, keys = cluster
    key_of, kind, role = PUBLISHED[name]
    pub = blocking_publisher(session, key_of(keys))
    try:
        before = stats(session, keys, role, "0")
        reset_peak_rss()
        start = peak_rss_mib()
        pub.put(bomb(kind))
        after = wait_stat(
            session, keys, role, "0", lambda d: d.get("rejected", 0) > before.get("rejected", 0), timeout=30.0
        )
        grown = peak_rss_mib() - start
        assert after["rejected"] == before.get("rejected", 0) + 1
        assert grown < 8 * BOMB_BYTES / 2**20, (
            f"peak RSS grew {grown:.0f} MiB for a {BOMB_BYTES >> 20} MiB payload"
        )
        if name == "insert":
            size = after["shard"]["size"]
            pub.put(make_fragment(WORKER, 10_000 + size, rows=5).encode())
            wait_stat(session, keys, "replay", "0", lambda d: d["shard"]["size"] == size + 5)
        if name == "episodes":
            n = after["added"]
            pub.put(make_episode(WORKER, 20_000 + n).encode())
            wait_stat(session, keys, "pool", "0", lambda d: d["added"] == n + 1)
    finally:
        pub.undeclare()
