"""Bad input over real Zenoh: every malformed message or query is rejected, counted and answered,
and each service then still serves the next correct request (nothing accepted before is lost).

One replay shard, the pool and the learner run in threads for the whole module, with
bus.max_payload_bytes=200_000 so an oversized payload is easy to build.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.session import blocking_publisher, payload_bytes
from shared.config import RunConfig
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Ack,
    EpisodeRecord,
    EpisodeRequest,
    ErrorReply,
    Message,
    RunSpec,
    SampleBatch,
    SampleRequest,
    StatsRequest,
    Weights,
    WeightsRequest,
    decode_message,
)
from shared.protocol.messages import Stats as StatsMsg
from shared.protocol.transitions import pack_columns
from shared.protocol.wire import encode_array
from shared.spec import run_spec
from tests.support.cluster import (
    client_session,
    make_episode,
    make_fragment,
    make_metrics,
    new_cfg,
    query_one,
    running,
    stats,
    wait_stat,
)
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration

MAX_PAYLOAD = 200_000
_seq = itertools.count(1)


@dataclass
class Env:
    cfg: RunConfig
    spec: RunSpec
    keys: Keys
    session: zenoh.Session
    pubs: dict[str, zenoh.Publisher]
    acks: list[Ack] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    shard_size: int = 0  # shard size after the last accepted insert (must never decrease)
    expected_rows: int = 0  # rows of every fragment the shard acknowledged as accepted

    def find_ack(self, pred: Callable[[Ack], bool]) -> Ack | None:
        with self.lock:
            return next((a for a in self.acks if pred(a)), None)

    def wait_accepted(self, seq: int, receiver: str) -> Ack:
        return wait_for(
            lambda: self.find_ack(lambda a: a.receiver == receiver and seq in a.accepted),
            10.0,
            what=f"ack of {seq} from {receiver}",
        )

    def wait_rejected(self, seq: int, receiver: str) -> tuple[int, str]:
        ack = wait_for(
            lambda: self.find_ack(lambda a: a.receiver == receiver and any(s == seq for s, _ in a.rejected)),
            10.0,
            what=f"rejection of {seq} from {receiver}",
        )
        assert seq not in ack.accepted
        return next(r for r in ack.rejected if r[0] == seq)


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    cfg = new_cfg(tmp_path_factory.mktemp("bad_input"), f"bus.max_payload_bytes={MAX_PAYLOAD}")
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    with client_session(cfg) as session:
        pubs = {
            "insert": blocking_publisher(session, keys.shard_insert(0)),
            "episodes": blocking_publisher(session, keys.pool_episodes),
            "metrics": blocking_publisher(session, keys.episode_metrics),
        }
        env = Env(cfg, spec, keys, session, pubs)

        def on_ack(sample: Any) -> None:
            try:
                ack = decode_message(payload_bytes(sample), (Ack,))
            except ValueError:
                return
            with env.lock:
                env.acks.append(ack)

        # Declared before any service starts, so the ack route exists before the first ack is sent.
        ack_sub = session.declare_subscriber(f"{keys.base}/ack/**", on_ack)
        # The pool and the learner count only workers of the run: this session holds the tokens of the
        # senders these tests use (the tests of non-members are in test_signal_integrity.py).
        tokens = [session.liveliness().declare_token(keys.alive("worker", name)) for name in WORKERS]
        services = [ReplayService(cfg, spec, 0), PoolService(cfg, spec), LearnerService(cfg, spec)]
        try:
            with running(session, cfg, services):
                for role in ("pool", "learner"):  # the tokens seen (this module's publishers never resend)
                    wait_stat(session, keys, role, "0", lambda d: d["workers"]["known"] == len(WORKERS))
                # Warm-up: the shard holds rows and the pool an episode before any bad input arrives.
                frag = make_fragment("warmup", next(_seq), rows=20)
                pubs["insert"].put(frag.encode())
                env.wait_accepted(frag.seq, "replay/0")
                ep = make_episode("warmup", next(_seq))
                pubs["episodes"].put(ep.encode())
                env.wait_accepted(ep.seq, "pool/0")
                env.shard_size = env.expected_rows = wait_stat(
                    session, keys, "replay", "0", lambda d: d["shard"]["size"] == 20, what="warm-up rows"
                )["shard"]["size"]
                yield env
        finally:
            for t in tokens:
                t.undeclare()
            ack_sub.undeclare()
            for p in pubs.values():
                p.undeclare()


# ---- building bad payloads -------------------------------------------------------------------------
def envelope(payload: bytes) -> dict[str, Any]:
    return msgpack.unpackb(payload, raw=False)


def pack(env: dict[str, Any]) -> bytes:
    return msgpack.packb(env, use_bin_type=True)


def with_version(payload: bytes, v: int) -> bytes:
    e = envelope(payload)
    e["v"] = v
    return pack(e)


def with_kind(payload: bytes, kind: str) -> bytes:
    e = envelope(payload)
    e["k"] = kind
    return pack(e)


def with_body(payload: bytes, **changes: Any) -> bytes:
    e = envelope(payload)
    e["b"].update(changes)
    return pack(e)


GARBAGE = b"\xc1\xc1 this is not msgpack \xff\x00\x13" * 4


def truncated(payload: bytes) -> bytes:
    return payload[: len(payload) // 2]


def as_dtype(msg: Message, name: str, dtype: Any) -> Message:
    """A copy of msg whose array `name` has another dtype (bypasses validation)."""
    return msg.model_copy(update={name: getattr(msg, name).astype(dtype)})


def rows_as_dtype(msg: Message, dtype: Any) -> bytes:
    """msg's payload with its packed transition rows sent as another dtype (a sender that cannot pack)."""
    block = pack_columns(msg.columns).block.astype(dtype)
    obs_dim = msg.columns["obs"].shape[1]
    return with_body(msg.encode(), columns={"obs_dim": obs_dim, **encode_array(block)})


def poisoned(msg: Message, name: str, value: float) -> Message:
    """A copy of msg with one value of column / array `name` set to NaN or inf."""
    if hasattr(msg, "columns"):
        cols = {k: v.copy() for k, v in msg.columns.items()}
        cols[name].flat[0] = value
        return msg.model_copy(update={"columns": cols})
    a = getattr(msg, name).copy()
    a.flat[0] = value
    return msg.model_copy(update={name: a})


# case: (payload builder(sender, seq) -> bytes, expected field prefix(es), sender readable?)
Case = tuple[Callable[[str, int], bytes], tuple[str, ...], bool]

FRAGMENT_CASES: dict[str, Case] = {
    "truncated": (lambda s, q: truncated(make_fragment(s, q).encode()), ("payload",), False),
    "garbage": (lambda s, q: GARBAGE, ("payload", "envelope"), False),
    "version99": (lambda s, q: with_version(make_fragment(s, q).encode(), 99), ("envelope.v",), False),
    "obs_dim_12": (lambda s, q: make_fragment(s, q, obs_dim=12).encode(), ("columns.obs",), True),
    "float64": (
        lambda s, q: rows_as_dtype(make_fragment(s, q), np.float64),
        ("columns.obs",),
        True,
    ),
    "nan": (lambda s, q: poisoned(make_fragment(s, q), "obs", np.nan).encode(), ("columns.obs",), True),
    "inf": (lambda s, q: poisoned(make_fragment(s, q), "reward", np.inf).encode(), ("columns.reward",), True),
    "oversized": (lambda s, q: make_fragment(s, q, rows=2000).encode(), ("payload",), True),
    "unknown_kind": (lambda s, q: with_kind(make_fragment(s, q).encode(), "bogus"), ("envelope.k",), True),
    "wrong_kind": (lambda s, q: StatsRequest().encode(), ("envelope.k",), False),
    "too_many_rows": (lambda s, q: make_fragment(s, q, rows=201).encode(), ("columns.reward",), True),
    # The rejection is acked under the (negative) seq as sent; the reason is not checked here.
    "negative_seq": (
        lambda s, q: with_body(make_fragment(s, q).encode(), seq=-q),
        ("experience.seq",),
        False,
    ),
    "extra_field": (lambda s, q: with_body(make_fragment(s, q).encode(), evil=1), ("experience.evil",), True),
}

EPISODE_CASES: dict[str, Case] = {
    "truncated": (lambda s, q: truncated(make_episode(s, q).encode()), ("payload",), False),
    "garbage": (lambda s, q: GARBAGE, ("payload", "envelope"), False),
    "version99": (lambda s, q: with_version(make_episode(s, q).encode(), 99), ("envelope.v",), False),
    "obs_dim_12": (lambda s, q: make_episode(s, q, obs_dim=12).encode(), ("episode.obs",), True),
    "float64": (
        lambda s, q: as_dtype(make_episode(s, q), "obs", np.float64).encode(),
        ("episode.obs",),
        True,
    ),
    "nan": (lambda s, q: poisoned(make_episode(s, q), "obs", np.nan).encode(), ("episode.obs",), True),
    "inf": (lambda s, q: poisoned(make_episode(s, q), "reward", np.inf).encode(), ("episode.reward",), True),
    "oversized": (lambda s, q: make_episode(s, q, steps=4000).encode(), ("payload",), True),
    "unknown_kind": (lambda s, q: with_kind(make_episode(s, q).encode(), "bogus"), ("envelope.k",), True),
    "too_long": (lambda s, q: make_episode(s, q, steps=101).encode(), ("episode.reward",), True),
}

METRICS_CASES: dict[str, tuple[Callable[[], bytes], tuple[str, ...]]] = {
    "truncated": (lambda: truncated(make_metrics().encode()), ("payload",)),
    "garbage": (lambda: GARBAGE, ("payload", "envelope")),
    "version99": (lambda: with_version(make_metrics().encode(), 99), ("envelope.v",)),
    "obs_dim_12": (lambda: make_metrics(obs_dim=12).encode(), ("episode_metrics.obs_mean",)),
    "float32": (
        lambda: as_dtype(make_metrics(), "obs_mean", np.float32).encode(),
        ("episode_metrics.obs_mean",),
    ),
    "nan": (lambda: poisoned(make_metrics(), "obs_m2", np.nan).encode(), ("episode_metrics.obs_m2",)),
    "inf_return": (lambda: make_metrics(episode_return=np.inf).encode(), ("episode_metrics.episode_return",)),
    "negative_m2": (lambda: poisoned(make_metrics(), "obs_m2", -1.0).encode(), ("episode_metrics.obs_m2",)),
    # Finite but implausible: its merge overflowed the normaliser to inf before (issue 36).
    "implausible_mean": (
        lambda: poisoned(make_metrics(), "obs_mean", 1e300).encode(),
        ("episode_metrics.obs_mean",),
    ),
    "oversized": (lambda: make_metrics(obs_dim=15_000).encode(), ("payload",)),
    "unknown_kind": (lambda: with_kind(make_metrics().encode(), "bogus"), ("envelope.k",)),
}


def _field_ok(text: str, prefixes: tuple[str, ...]) -> bool:
    return any(text.startswith(p) for p in prefixes)


def _counter(data: dict[str, Any], name: str) -> int:
    return int(data.get(name, 0))


# ---- replay shard inserts --------------------------------------------------------------------------
def _valid_insert_grows_shard(env: Env, sender: str, rows: int = 7) -> None:
    before = stats(env.session, env.keys, "replay", "0")["shard"]["size"]
    assert before >= env.shard_size, "the shard lost rows it had accepted"
    frag = make_fragment(sender, next(_seq), rows=rows)
    env.pubs["insert"].put(frag.encode())
    env.wait_accepted(frag.seq, "replay/0")
    data = wait_stat(
        env.session,
        env.keys,
        "replay",
        "0",
        lambda d: d["shard"]["size"] >= before + rows,
        what="shard growth",
    )
    assert data["shard"]["size"] == before + rows
    env.shard_size = data["shard"]["size"]
    env.expected_rows += rows


@pytest.mark.parametrize("case", list(FRAGMENT_CASES))
def test_bad_fragment_is_rejected_then_shard_still_inserts(env: Env, case: str) -> None:
    build, fields, readable = FRAGMENT_CASES[case]
    sender, seq = f"bad-frag-{case}", next(_seq)
    before = stats(env.session, env.keys, "replay", "0")
    env.pubs["insert"].put(build(sender, seq))
    after = wait_stat(
        env.session,
        env.keys,
        "replay",
        "0",
        lambda d: _counter(d, "rejected.insert") > _counter(before, "rejected.insert"),
        what=f"{case} fragment rejected",
    )
    assert _counter(after, "rejected") == _counter(before, "rejected") + 1
    assert _counter(after, "fragments_inserted") == _counter(before, "fragments_inserted")
    # the compiled path left it to decode_fragment, which named the field
    assert _counter(after, "fragments_decoded_slowly") == _counter(before, "fragments_decoded_slowly") + 1
    assert after["shard"]["size"] == before["shard"]["size"]
    assert not any(k.startswith("errors.") for k in after), after
    if readable:
        _, reason = env.wait_rejected(seq, "replay/0")
        assert _field_ok(reason, fields), reason
    _valid_insert_grows_shard(env, sender)


# ---- pool episodes ---------------------------------------------------------------------------------
def _valid_episode_is_served(env: Env, sender: str) -> None:
    before = stats(env.session, env.keys, "pool", "0")
    ep = make_episode(sender, next(_seq), steps=5)
    env.pubs["episodes"].put(ep.encode())
    env.wait_accepted(ep.seq, "pool/0")
    after = wait_stat(
        env.session,
        env.keys,
        "pool",
        "0",
        lambda d: d["added"] > before["added"],
        what="pool episode added",
    )
    assert after["added"] == before["added"] + 1
    assert after["episodes"] == before["episodes"] + 1
    reply = query_one(env.session, env.keys.pool_sample, EpisodeRequest())
    assert isinstance(reply, EpisodeRecord), reply
    reply.check(env.spec)
    assert reply.success


@pytest.mark.parametrize("case", list(EPISODE_CASES))
def test_bad_episode_is_rejected_then_pool_still_serves(env: Env, case: str) -> None:
    build, fields, readable = EPISODE_CASES[case]
    sender, seq = f"bad-ep-{case}", next(_seq)
    before = stats(env.session, env.keys, "pool", "0")
    env.pubs["episodes"].put(build(sender, seq))
    after = wait_stat(
        env.session,
        env.keys,
        "pool",
        "0",
        lambda d: _counter(d, "rejected.episode") > _counter(before, "rejected.episode"),
        what=f"{case} episode rejected",
    )
    assert _counter(after, "rejected") == _counter(before, "rejected") + 1
    assert after["episodes"] == before["episodes"] and after["added"] == before["added"]
    assert not any(k.startswith("errors.") for k in after), after
    if readable:
        _, reason = env.wait_rejected(seq, "pool/0")
        assert _field_ok(reason, fields), reason
    _valid_episode_is_served(env, sender)


def test_unsuccessful_episode_is_refused_with_a_reason(env: Env) -> None:
    sender, seq = "bad-ep-unsuccessful", next(_seq)
    before = stats(env.session, env.keys, "pool", "0")
    env.pubs["episodes"].put(make_episode(sender, seq, success=False).encode())
    _, reason = env.wait_rejected(seq, "pool/0")
    assert reason.startswith("episode.success"), reason
    after = stats(env.session, env.keys, "pool", "0")
    assert _counter(after, "rejected.unsuccessful") == _counter(before, "rejected.unsuccessful") + 1
    assert after["added"] == before["added"]
    _valid_episode_is_served(env, sender)


def test_resent_unsuccessful_episode_is_refused_again(env: Env) -> None:
    """A resend (the first rejection's ack was lost) must be refused again, not acked as a duplicate."""
    sender, seq = "bad-ep-unsuccessful-resent", next(_seq)
    payload = make_episode(sender, seq, success=False).encode()

    def rejections() -> int:
        with env.lock:
            return sum(1 for a in env.acks if a.receiver == "pool/0" and any(s == seq for s, _ in a.rejected))

    for attempt in (1, 2):
        env.pubs["episodes"].put(payload)
        wait_for(lambda n=attempt: rejections() >= n, 10.0, what=f"rejection {attempt}")
    assert env.find_ack(lambda a: a.receiver == "pool/0" and seq in a.accepted) is None
    _valid_episode_is_served(env, sender)


# Worker ids this module's episodes and metrics come from (make_metrics: actor "test", worker 0).
WORKERS = [
    "warmup", "test.w0", "bad-ep-unsuccessful", "bad-ep-unsuccessful-resent",
    *(f"bad-ep-{case}" for case in EPISODE_CASES),
]  # fmt: skip


# ---- learner metrics -------------------------------------------------------------------------------
@pytest.mark.parametrize("case", list(METRICS_CASES))
def test_bad_metrics_are_rejected_then_learner_still_counts(env: Env, case: str) -> None:
    build, _fields = METRICS_CASES[case]
    before = stats(env.session, env.keys, "learner", "0")
    env.pubs["metrics"].put(build())
    after = wait_stat(
        env.session,
        env.keys,
        "learner",
        "0",
        lambda d: _counter(d, "rejected.metrics") > _counter(before, "rejected.metrics"),
        what=f"{case} metrics rejected",
    )
    assert _counter(after, "rejected") == _counter(before, "rejected") + 1
    assert after["env_steps"] == before["env_steps"]
    assert not any(k.startswith("errors.") for k in after), after
    # The next correct message is counted.
    env.pubs["metrics"].put(make_metrics(length=3).encode())
    wait_stat(
        env.session,
        env.keys,
        "learner",
        "0",
        lambda d: d["env_steps"] == before["env_steps"] + 3,
        what="valid metrics counted",
    )


# ---- queries ---------------------------------------------------------------------------------------
def _pad(payload: bytes) -> bytes:
    return with_body(payload, pad=b"x" * (MAX_PAYLOAD + 1000))


def _query_cases(valid: Message) -> dict[str, tuple[bytes | None, tuple[str, ...]]]:
    kind = valid.KIND
    raw = valid.encode()
    return {
        "no_payload": (None, ("payload",)),
        "truncated": (truncated(raw) if len(raw) > 1 else b"\x85", ("payload",)),
        "garbage": (GARBAGE, ("payload", "envelope")),
        "version99": (with_version(raw, 99), ("envelope.v",)),
        "oversized": (_pad(raw), ("payload",)),
        "unknown_kind": (with_kind(raw, "bogus"), ("envelope.k",)),
        "wrong_kind": (make_metrics().encode(), ("envelope.k",)),
        "extra_field": (with_body(raw, evil=1), (f"{kind}.evil",)),
    }


def _valid_sample(env: Env) -> None:
    reply = query_one(env.session, env.keys.shard_sample(0), SampleRequest(batch_size=32))
    assert isinstance(reply, SampleBatch), reply
    reply.check(env.spec)
    assert reply.indices.shape == (32,) and reply.columns["obs"].shape == (32, env.spec.obs_dim)
    assert reply.shard_id == 0


def _valid_pool_sample(env: Env) -> None:
    reply = query_one(env.session, env.keys.pool_sample, EpisodeRequest())
    assert isinstance(reply, EpisodeRecord), reply
    reply.check(env.spec)


def _valid_weights(env: Env) -> None:
    reply = query_one(env.session, env.keys.weights, WeightsRequest(have_version=-1))
    assert isinstance(reply, Weights), reply
    assert reply.version >= 1 and reply.arrays
    assert reply.obs_mean.shape == (env.spec.obs_dim,)


def _valid_stats(env: Env) -> None:
    reply = query_one(env.session, env.keys.stats("replay", "0"), StatsRequest())
    assert isinstance(reply, StatsMsg) and reply.role == "replay" and reply.instance == "0"


QUERY_TARGETS: dict[
    str, tuple[Callable[[Keys], str], Message, tuple[str, str], str, Callable[[Env], None]]
] = {
    # name: (key, a valid request, (role, instance), counter tag, check of a valid request)
    "shard_sample": (
        lambda k: k.shard_sample(0),
        SampleRequest(batch_size=32),
        ("replay", "0"),
        "sample",
        _valid_sample,
    ),
    "pool_sample": (lambda k: k.pool_sample, EpisodeRequest(), ("pool", "0"), "sample", _valid_pool_sample),
    "weights": (
        lambda k: k.weights,
        WeightsRequest(have_version=-1),
        ("learner", "0"),
        "weights",
        _valid_weights,
    ),
    "stats": (lambda k: k.stats("replay", "0"), StatsRequest(), ("replay", "0"), "stats", _valid_stats),
}

QUERY_PARAMS = [
    (target, case) for target, (_, valid, *_rest) in QUERY_TARGETS.items() for case in _query_cases(valid)
]
SPECIAL_QUERIES: dict[str, tuple[str, bytes, tuple[str, ...]]] = {
    "batch_size_0": ("shard_sample", SampleRequest(batch_size=0).encode(), ("sample_request.batch_size",)),
    "batch_size_1e9": (
        "shard_sample",
        SampleRequest(batch_size=10**9).encode(),
        ("sample_request.batch_size",),
    ),
    "batch_size_negative": (
        "shard_sample",
        SampleRequest(batch_size=-5).encode(),
        ("sample_request.batch_size",),
    ),
    "batch_size_nan": (
        "shard_sample",
        with_body(SampleRequest(batch_size=1).encode(), batch_size=float("nan")),
        ("sample_request.batch_size",),
    ),
    "batch_size_list": (
        "shard_sample",
        with_body(SampleRequest(batch_size=1).encode(), batch_size=[32]),
        ("sample_request.batch_size",),
    ),
    "have_version_inf": (
        "weights",
        with_body(WeightsRequest().encode(), have_version=float("inf")),
        ("weights_request.have_version",),
    ),
}


def _bad_query(env: Env, target: str, payload: bytes | None, fields: tuple[str, ...]) -> None:
    key_of, _valid, (role, instance), tag, check_valid = QUERY_TARGETS[target]
    before = stats(env.session, env.keys, role, instance)
    reply = query_one(env.session, key_of(env.keys), payload)
    assert isinstance(reply, ErrorReply), reply
    assert _field_ok(reply.field, fields), (reply.field, reply.reason)
    assert reply.reason
    after = stats(env.session, env.keys, role, instance)
    assert _counter(after, f"rejected.{tag}") == _counter(before, f"rejected.{tag}") + 1
    assert _counter(after, "rejected") == _counter(before, "rejected") + 1
    assert not any(k.startswith("errors.") for k in after), after
    check_valid(env)
    if role == "replay":
        assert after["shard"]["size"] >= env.shard_size, "the shard lost rows it had accepted"


@pytest.mark.parametrize(("target", "case"), QUERY_PARAMS)
def test_bad_query_gets_error_reply_then_service_still_answers(env: Env, target: str, case: str) -> None:
    payload, fields = _query_cases(QUERY_TARGETS[target][1])[case]
    _bad_query(env, target, payload, fields)


@pytest.mark.parametrize("case", list(SPECIAL_QUERIES))
def test_bad_query_values_get_error_reply(env: Env, case: str) -> None:
    target, payload, fields = SPECIAL_QUERIES[case]
    _bad_query(env, target, payload, fields)


def test_nothing_accepted_is_lost(env: Env) -> None:
    """After all the bad input above, every accepted fragment and episode is still held."""
    shard = stats(env.session, env.keys, "replay", "0")
    assert shard["shard"]["size"] == env.expected_rows == env.shard_size
    assert shard["shard"]["inserted"]["agent"] == env.expected_rows
    pool = stats(env.session, env.keys, "pool", "0")
    assert pool["episodes"] == pool["added"] - pool["evicted"]
