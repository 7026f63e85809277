"""The shard's compiled burst parser (services/replay/ingest.py) against decode_fragment, and the ring copy
it feeds (ReplayShard.add_from_buffer) against add_rows."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.replay.buffer import ReplayShard
from services.replay.ingest import DATA, OK, PLAIN, ROWS, SEQ, FragmentParser
from shared.protocol.fast_codecs import decode_fragment, encode_fragment
from shared.protocol.messages import RunSpec
from shared.protocol.transitions import pack_columns, random_columns
from shared.protocol.wire import WIRE_VERSION, WireError

pytestmark = pytest.mark.unit
SPEC = RunSpec(obs_dim=13, act_dim=6, max_fragment_rows=200, max_sample_batch=1024)
WIDTH = 13 + 6 + 1 + 13 + 1 + 1


def _cols(rows: int, seed: int = 0) -> dict[str, np.ndarray]:
    return random_columns(np.random.default_rng(seed), 13, 6, rows)


def _payload(sender="a.w0", inc="0123456789abcdef", seq=11, worker=2, pv=-1, rows=6, seed=0) -> bytes:
    return encode_fragment(sender, inc, seq, worker, pv, _cols(rows, seed))


def _rows_of(buf: np.ndarray, row: list[int]) -> np.ndarray:
    return buf[row[DATA] : row[DATA] + 4 * WIDTH * row[ROWS]].view(np.float32).reshape(row[ROWS], WIDTH)


def _agrees(parser: FragmentParser, payloads: list[bytes]) -> list[bool]:
    """For each payload: when the parser takes it, decode_fragment takes it too, with the same values."""
    buf, info = parser.parse(payloads)
    plain = []
    for payload, row in zip(payloads, info, strict=True):
        if row[OK] != PLAIN:
            plain.append(False)
            continue
        sender, inc, seq, rows, _ = decode_fragment(payload, SPEC, parser.max_bytes)
        assert parser.ids(buf, row) == (sender, inc)
        assert row[SEQ] == seq
        assert np.array_equal(_rows_of(buf, row), rows)
        plain.append(True)
    return plain


def test_the_workers_fragments_are_read_with_decode_fragments_values() -> None:
    payloads = [
        _payload(seq=s, worker=w, pv=pv, rows=r, sender=snd, seed=i)
        for i, (s, w, pv, r, snd) in enumerate([
            (1, 0, -1, 1, "a"), (127, 128, 0, 50, "actor-0.w12"), (70_000, 2**16, 2**31, 200, "x" * 31),
            (2**40, 3, 2**33, 7, "y" * 32), (2**63 - 1, 2**63 - 1, 2**63 - 1, 2, "z_" * 100),
        ])
    ]  # fmt: skip
    assert _agrees(FragmentParser(SPEC, 1 << 20), payloads) == [True] * 5


def _body(payload: bytes) -> dict:
    return msgpack.unpackb(payload)["b"]


def _raw(body: dict, env: dict | None = None) -> bytes:
    return msgpack.packb({"v": WIRE_VERSION, "k": "experience", "b": body, **(env or {})}, use_bin_type=True)


def _wide_ints(payload: bytes) -> bytes:
    """The same message with every int as a 64-bit msgpack int (valid msgpack, not the workers' form)."""
    body = _body(payload)
    out = bytearray(
        b"\x83\xa1v\xd3" + WIRE_VERSION.to_bytes(8, "big", signed=True) + b"\xa1k\xaaexperience\xa1b\x86"
    )
    for k in ("sender", "incarnation", "seq", "worker", "policy_version"):
        out += msgpack.packb(k)
        v = body[k]
        out += (b"\xd3" + v.to_bytes(8, "big", signed=True)) if isinstance(v, int) else msgpack.packb(v)
    cols = body["columns"]
    out += (
        msgpack.packb("columns")
        + b"\x84"
        + msgpack.packb("obs_dim")
        + b"\xcf"
        + cols["obs_dim"].to_bytes(8, "big")
    )
    out += msgpack.packb("dtype") + msgpack.packb("float32") + msgpack.packb("shape") + b"\x92"
    out += b"".join(b"\xd2" + d.to_bytes(4, "big", signed=True) for d in cols["shape"])
    out += msgpack.packb("data") + b"\xc6" + len(cols["data"]).to_bytes(4, "big") + cols["data"]
    assert msgpack.unpackb(bytes(out)) == msgpack.unpackb(payload)
    return bytes(out)


def test_other_valid_encodings_are_read_or_left_to_decode_fragment() -> None:
    good = _payload()
    body = _body(good)
    reordered = _raw({k: body[k] for k in reversed(list(body))})
    extra_envelope_key = _raw(body, {"x": 1})
    cols_reordered = _raw(
        {**body, "columns": {k: body["columns"][k] for k in ("data", "shape", "dtype", "obs_dim")}}
    )
    float_worker = _raw({**body, "worker": 2.0})  # the model's int field takes a whole float
    others = [reordered, extra_envelope_key, cols_reordered, float_worker]
    parser = FragmentParser(SPEC, 1 << 20)
    assert _agrees(parser, [_wide_ints(good), *others]) == [True, False, False, False, False]
    for payload in others:  # the general path takes them all
        assert decode_fragment(payload, SPEC)[2] == 11


def _bad_variants() -> list[tuple[str, bytes]]:
    good = _payload()
    body = _body(good)
    cols = body["columns"]
    nan = np.frombuffer(cols["data"], np.float32).copy()
    nan[40] = np.nan
    inf = nan.copy()
    inf[40] = -np.inf

    def with_value(row: int, col: int, value: float) -> bytes:  # one row's one value changed
        rows = np.frombuffer(cols["data"], np.float32).reshape(-1, WIDTH).copy()
        rows[row, col] = value
        return _raw({**body, "columns": {**cols, "data": rows.tobytes()}})

    out = [
        ("an action of 1.01", with_value(3, 13 + 5, 1.01)),
        ("an action of -1.5", with_value(0, 13, -1.5)),
        ("done of 0.5", with_value(5, WIDTH - 2, 0.5)),
        ("done of 2", with_value(2, WIDTH - 2, 2.0)),
        ("discount of 1.2", with_value(4, WIDTH - 1, 1.2)),
        ("discount of -0.1", with_value(1, WIDTH - 1, -0.1)),
        ("an obs of 2e6", with_value(2, 4, 2e6)),  # finite, not plausible (issue 36)
        ("a reward of -3e38", with_value(1, 13 + 6, -3e38)),
        ("a next_obs of 1.5e6", with_value(5, 13 + 6 + 1 + 12, 1.5e6)),
        ("a NaN", _raw({**body, "columns": {**cols, "data": nan.tobytes()}})),
        ("an inf", _raw({**body, "columns": {**cols, "data": inf.tobytes()}})),
        ("newline in sender", _raw({**body, "sender": "a.w0\n"})),
        ("upper-case incarnation", _raw({**body, "incarnation": "0123456789ABCDEF"})),
        ("short incarnation", _raw({**body, "incarnation": "0123"})),
        ("empty sender", _raw({**body, "sender": ""})),
        ("sender of 201", _raw({**body, "sender": "s" * 201})),
        ("bool seq", _raw({**body, "seq": True})),
        ("negative seq", _raw({**body, "seq": -1})),
        ("seq of 2**63", _raw({**body, "seq": 2**63})),
        ("policy_version -2", _raw({**body, "policy_version": -2})),
        ("obs_dim of another run", _raw({**body, "columns": {**cols, "obs_dim": 12}})),
        ("float64 rows", _raw({**body, "columns": {**cols, "dtype": "float64"}})),
        ("dtype as bytes", _raw({**body, "columns": {**cols, "dtype": b"float32"}})),
        ("another width", _raw({**body, "columns": {**cols, "shape": [7, 30]}})),
        ("too few bytes", _raw({**body, "columns": {**cols, "data": cols["data"][:-4]}})),
        ("too many rows", _raw({**body, "columns": {**cols, "shape": [201, WIDTH],
                                                    "data": np.zeros((201, WIDTH), np.float32).tobytes()}})),
        ("no rows", _raw({**body, "columns": {**cols, "shape": [0, WIDTH], "data": b""}})),
        ("data as str", _raw({**body, "columns": {**cols, "data": "x" * len(cols["data"])}})),
        ("version 2", msgpack.packb({"v": 2, "k": "experience", "b": body}, use_bin_type=True)),
        ("another kind", msgpack.packb({"v": WIRE_VERSION, "k": "experiencf", "b": body}, use_bin_type=True)),
        ("a byte after it", good + b"\x00"),
        ("truncated", good[:-1]),
        ("empty", b""),
        ("garbage", b"\x93garbage"),
    ]  # fmt: skip
    return out


@pytest.mark.parametrize(("name", "payload"), _bad_variants(), ids=[n for n, _ in _bad_variants()])
def test_what_decode_fragment_refuses_is_never_taken(name: str, payload: bytes) -> None:
    buf, info = FragmentParser(SPEC, 1 << 20).parse([_payload(seq=1), payload, _payload(seq=2)])
    assert [r[OK] for r in info] == [PLAIN, 0, PLAIN]  # and its neighbours in the burst are unharmed
    with pytest.raises(WireError):
        decode_fragment(payload, SPEC)


def test_a_payload_over_the_size_limit_is_left_to_decode_fragment() -> None:
    small, big = _payload(rows=2, seq=1), _payload(rows=9, seq=2)
    parser = FragmentParser(SPEC, len(big) - 1)
    buf, info = parser.parse([small, big, small])
    assert [r[OK] for r in info] == [PLAIN, 0, PLAIN]
    assert buf.size == 2 * len(small)  # the oversized one is not even copied
    assert _agrees(parser, [small, big, small]) == [True, False, True]
    with pytest.raises(WireError, match="exceeds the limit"):
        decode_fragment(big, SPEC, len(big) - 1)


@settings(max_examples=300)
@given(st.data())
def test_a_corrupted_fragment_is_taken_only_as_decode_fragment_takes_it(data: st.DataObject) -> None:
    good = bytearray(_payload(rows=3, seq=data.draw(st.integers(0, 2**63 - 1))))
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(good) - 1))
        good[at] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(good)))
    _agrees(FragmentParser(SPEC, 1 << 20), [bytes(good[:cut]), bytes(good)])


# ---- the ring copy ---------------------------------------------------------------------------------
def _shard(capacity: int) -> ReplayShard:
    return ReplayShard(capacity=capacity, obs_dim=13, act_dim=6, demo_capacity=0, der_enabled=False, seed=0)


@settings(max_examples=60)
@given(
    st.integers(8, 40), st.lists(st.lists(st.integers(1, 9), min_size=1, max_size=6), min_size=1, max_size=6)
)
def test_add_from_buffer_stores_what_add_rows_stores(capacity: int, bursts: list[list[int]]) -> None:
    a, b = _shard(capacity), _shard(capacity)
    parser = FragmentParser(SPEC, 1 << 20)
    seed = 0
    for counts in bursts:
        payloads = []
        for n in counts:
            seed += 1
            payloads.append(_payload(rows=n, seq=seed, seed=seed))
        buf, info = parser.parse(payloads)
        assert all(r[OK] == PLAIN for r in info)
        a.add_from_buffer(buf, [r[DATA] for r in info], [r[ROWS] for r in info])
        b.add_rows([_rows_of(buf, r) for r in info])
    sa, sb = a.state_dict(), b.state_dict()
    assert sa[0] == sb[0]
    for k in sa[1]:
        assert np.array_equal(sa[1][k], sb[1][k]), k
    assert a.size == b.size and a.priority_sum() == b.priority_sum()
    assert a.stats() == b.stats()


def test_add_from_buffer_reads_rows_at_any_alignment() -> None:
    block = pack_columns(_cols(3, 7)).block
    shard = _shard(16)
    raw = b"\x00" + block.tobytes()  # the rows start at byte 1
    shard.add_from_buffer(np.frombuffer(raw, np.uint8), [1], [3])
    assert np.array_equal(shard._rows[:3], block)
