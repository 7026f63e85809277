"""Decompression bombs (issue 36, class 2): a payload's decoding is bounded before anything is unpacked.

`count_items` is checked against a naive count of what msgpack.unpackb builds; decode_message against
payloads whose bytes are few but whose unpacked objects are many, with the memory the refusal takes."""

from __future__ import annotations

import random
import struct
import tracemalloc
from typing import Any

import msgpack
import numpy as np
import pytest

from shared.protocol.messages import (
    EpisodeRequest,
    ErrorReply,
    ExperienceFragment,
    SampleRequest,
    Stats,
    StatsRequest,
    Weights,
    decode_limits,
    decode_message,
)
from shared.protocol.msgpack_bounds import BoundsError, NotMsgpack, count_items
from shared.protocol.wire import DEFAULT_MAX_PAYLOAD_BYTES, MAX_DEPTH, WIRE_VERSION, WireError, encode

pytestmark = pytest.mark.unit


def naive_items(obj: Any) -> int:
    """Every value msgpack.unpackb creates, map keys included (the reference for count_items)."""
    if isinstance(obj, dict):
        return 1 + sum(naive_items(k) + naive_items(v) for k, v in obj.items())
    if isinstance(obj, list):
        return 1 + sum(naive_items(v) for v in obj)
    return 1


def random_value(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if depth < 4 and r < 0.15:
        return {f"k{i}": random_value(rng, depth + 1) for i in range(rng.choice((0, 1, 15, 16, 17)))}
    if depth < 4 and r < 0.3:
        if rng.random() < 0.02:  # an array16/array32 boundary, of scalars
            return [rng.randrange(-(2**40), 2**40) for _ in range(rng.choice((65535, 65536)))]
        return [random_value(rng, depth + 1) for _ in range(rng.choice((0, 1, 15, 16, 17)))]
    size = rng.choice((0, 1, 31, 32, 255, 256, 65535, 65536))  # each length field's edges
    return rng.choice([
        None, True, False, 0, 1, -1, 127, 128, -32, -33, 255, 256, 65535, 65536, -(2**31), 2**32, 2**63 - 1,
        -(2**63), 2**64 - 1, 0.5, float("inf"), "x" * size, b"\0" * size,
    ])  # fmt: skip


def test_count_items_matches_what_unpacking_builds() -> None:
    rng = random.Random(0)
    for _ in range(150):
        obj = random_value(rng)
        payload = msgpack.packb(obj, use_bin_type=True)
        assert count_items(payload, 10**9, 64) == naive_items(msgpack.unpackb(payload, raw=False))


def test_count_items_stops_at_the_first_item_past_the_limit() -> None:
    payload = msgpack.packb([{}] * 1000)
    assert count_items(payload, 1001, 4) == 1001
    with pytest.raises(BoundsError, match="more than 1000 msgpack items"):
        count_items(payload, 1000, 4)


def test_count_items_refuses_deep_nesting() -> None:
    deep: Any = 0
    for _ in range(10):
        deep = [deep]
    assert count_items(msgpack.packb(deep), 100, 10) == 11
    with pytest.raises(BoundsError, match="nested deeper than 9 levels"):
        count_items(msgpack.packb(deep), 100, 9)


@pytest.mark.parametrize(
    ("payload", "words"),
    [
        (b"", "truncated"),
        (b"\x92\x01", "truncated"),  # an array of 2 with one item
        (b"\xdd\xff\xff\xff\xff", "truncated"),  # 4 billion items announced, none there
        (b"\xc6\x00\x01\x00\x00abc", "runs past the end"),  # bin32 of 65,536 bytes, 3 there
        (b"\xda\x00", "truncated"),  # a str16's length cut short
        (b"\xc1", "not msgpack"),
        (b"\xd4\x01\x00", "ext type"),
        (b"\x01\x02", "after the message's one object"),
    ],
)
def test_count_items_refuses_what_is_not_msgpack(payload: bytes, words: str) -> None:
    with pytest.raises(NotMsgpack, match=words):
        count_items(payload, 10**6, 32)


def bomb(kind: str, n: int) -> bytes:
    """A well-formed envelope of `kind` whose body holds n empty maps: n + 8 bytes, about 72 n of memory."""
    head = msgpack.packb({"v": WIRE_VERSION, "k": kind})
    body = b"\x81" + msgpack.packb("x") + b"\xdd" + struct.pack(">I", n) + b"\x80" * n
    return bytes([head[0] + 1]) + head[1:] + msgpack.packb("b") + body


def test_the_bomb_is_one_when_unpacked_whole() -> None:
    """The reference: msgpack itself builds every one of the maps (about 64 bytes each)."""
    payload = bomb("experience", 200_000)
    tracemalloc.start()
    try:
        msgpack.unpackb(payload, raw=False)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak > 40 * len(payload)


@pytest.mark.parametrize("cls", [ExperienceFragment, Weights, Stats])
def test_a_bomb_of_a_large_kind_is_refused_by_its_item_limit_without_unpacking(cls: type) -> None:
    n = cls.MAX_ITEMS * 8
    payload = bomb(cls.KIND, n)
    assert len(payload) < DEFAULT_MAX_PAYLOAD_BYTES
    tracemalloc.start()
    try:
        with pytest.raises(WireError) as e:
            decode_message(payload, (cls,))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert e.value.field == "payload"
    assert f"more than {cls.MAX_ITEMS} msgpack items" in e.value.reason
    assert f"for {cls.KIND}" in e.value.reason
    assert peak < 1024 * 1024, f"refusing it took {peak} bytes"


@pytest.mark.parametrize("cls", [StatsRequest, SampleRequest, EpisodeRequest])
def test_a_query_larger_than_its_kind_is_refused_by_size(cls: type) -> None:
    payload = bomb(cls.KIND, 1_000_000)
    with pytest.raises(WireError) as e:
        decode_message(payload, (cls,))
    assert e.value.field == "payload"
    assert f"exceeds the limit of {cls.MAX_BYTES} bytes for {cls.KIND}" in e.value.reason


def test_limits_are_the_largest_expected_and_never_past_the_bus() -> None:
    assert decode_limits((StatsRequest,), 1 << 30) == (
        StatsRequest.MAX_BYTES,
        StatsRequest.MAX_ITEMS,
        "stats_request",
    )
    got = decode_limits((Stats, ErrorReply), 1 << 30)
    assert got == (Stats.MAX_BYTES, Stats.MAX_ITEMS, "stats/error")
    assert decode_limits((Stats,), 1000)[0] == 1000
    assert decode_limits((ExperienceFragment,), 12345)[0] == 12345  # None: the bus's limit


def test_deep_nesting_is_refused_with_the_limit() -> None:
    deep: Any = 0
    for _ in range(MAX_DEPTH + 5):
        deep = [deep]
    padding = "x" * Stats.MAX_ITEMS  # a payload past the item limit in bytes is walked
    payload = encode("stats", {"role": padding, "instance": "0", "data": {"d": deep}})
    with pytest.raises(WireError, match=f"deeper than {MAX_DEPTH}"):
        decode_message(payload, (Stats,))
    # A smaller one is not walked (it cannot hold more items than bytes): msgpack's own stack bounds it.
    with pytest.raises(WireError, match="not valid msgpack"):
        decode_message(b"\x91" * 2000 + b"\x00", (Stats,))


def test_real_messages_fit_their_limits() -> None:
    """A large service's stats (512 workers of 40 counters) and a large net's weights decode."""
    workers = {f"w{i}": {f"counter_{j}": j * 1.5 for j in range(40)} for i in range(512)}
    stats = Stats(role="actor", instance="0", data={"workers": workers, "rss_mib": 12.0})
    assert decode_message(stats.encode(), (Stats,)) == stats
    arrays = {f"layer{i}.weight": np.zeros((64, 64), np.float32) for i in range(400)}
    w = Weights(
        incarnation="0123456789abcdef", version=3, arrays=arrays, obs_count=1,
        obs_mean=np.zeros(4), obs_m2=np.zeros(4), obs_clip=5.0,
    )  # fmt: skip
    got = decode_message(w.encode(), (Weights,))
    assert isinstance(got, Weights) and sorted(got.arrays) == sorted(arrays)
