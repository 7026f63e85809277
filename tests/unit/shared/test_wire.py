"""The wire codec and message validation, without transport."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.protocol.fast_codecs import decode_fragment, decode_sample_reply, encode_ack, encode_fragment
from shared.protocol.messages import (
    Ack,
    Empty,
    ErrorReply,
    ExperienceFragment,
    PriorityUpdate,
    RunSpec,
    SampleBatch,
    SampleRequest,
    WeightsRequest,
    decode_message,
    peek_sender,
)
from shared.protocol.transitions import COLUMNS, PackedColumns, empty_columns, pack_columns, random_columns
from shared.protocol.wire import (
    WIRE_VERSION,
    WireError,
    decode_array,
    decode_envelope,
    encode_array,
    mp_bin_header,
    mp_int,
    mp_str,
)

pytestmark = pytest.mark.unit
SPEC = RunSpec(obs_dim=13, act_dim=6, max_fragment_rows=200, max_sample_batch=1024)


def _fragment(rows: int = 5, **cols) -> ExperienceFragment:
    c = empty_columns(13, 6, rows)
    c.update(cols)
    return ExperienceFragment(
        sender="a.w0", incarnation="0123456789abcdef", seq=3, worker=0, policy_version=1, columns=c
    )


def _raw(kind: str, body: dict, v=WIRE_VERSION) -> bytes:
    return msgpack.packb({"v": v, "k": kind, "b": body}, use_bin_type=True)


def test_array_round_trip_keeps_dtype_shape_and_values():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    b = decode_array(encode_array(a), "x")
    assert b.dtype == np.float32 and b.shape == (3, 4) and np.array_equal(a, b)
    assert b.flags.writeable


def test_array_with_wrong_byte_count_names_the_field():
    enc = encode_array(np.zeros((2, 3), np.float32))
    enc["shape"] = [2, 4]
    with pytest.raises(WireError, match=r"obs\.data: 24 bytes, shape \[2, 4\] of float32 needs 32"):
        decode_array(enc, "obs")


def test_fragment_round_trip():
    msg = decode_message(_fragment().encode(), (ExperienceFragment,), SPEC)
    assert msg.seq == 3 and msg.columns["obs"].shape == (5, 13)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\x93\x01", "not valid msgpack"),
        (msgpack.packb([1, 2, 3]), "envelope: expected a map"),
        (_raw("experience", {}, v=1), "version 1 is not supported"),
        (_raw("experience", {}, v=True), "version True is not supported"),
        (_raw("experience", {}, v=2.0), "version 2.0 is not supported"),
        (_raw("no_such_kind", {}), "unknown kind 'no_such_kind'"),
        (_raw("sample_request", {"batch_size": 8}), "not accepted here"),
    ],
)
def test_envelope_errors(payload, match):
    with pytest.raises(WireError, match=match):
        decode_message(payload, (ExperienceFragment,), SPEC)


def test_size_limit_checked_before_parsing():
    payload = _fragment(rows=150).encode()
    with pytest.raises(WireError, match=rf"payload: {len(payload)} bytes exceeds the limit of 1000 bytes"):
        decode_message(payload, (ExperienceFragment,), SPEC, max_bytes=1000)


def _with_block(payload: bytes, block: np.ndarray, obs_dim: int = 13) -> bytes:
    """A fragment payload whose packed rows are replaced by `block` (any dtype or shape) as sent."""
    env = msgpack.unpackb(payload, raw=False)
    env["b"]["columns"] = {"obs_dim": obs_dim, **encode_array(block)}
    return msgpack.packb(env, use_bin_type=True)


def test_shape_dtype_and_finite_checks_name_the_column():
    # A fragment of a run with 12-wide observations: obs and next_obs are 12 wide, packed as sent.
    narrow = _fragment(obs=np.zeros((5, 12), np.float32), next_obs=np.zeros((5, 12), np.float32))
    with pytest.raises(WireError, match=r"columns\.obs: shape \(5, 12\) != expected \(5, 13\)"):
        decode_message(narrow.encode(), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"columns\.action: shape \(5, 5\) != expected \(5, 6\)"):
        decode_message(_fragment(action=np.zeros((5, 5), np.float32)).encode(), (ExperienceFragment,), SPEC)
    wide = _with_block(_fragment().encode(), np.zeros((5, 35), np.float64))
    with pytest.raises(WireError, match=r"columns\.obs: dtype float64 != expected float32"):
        decode_message(wide, (ExperienceFragment,), SPEC)
    bad = np.zeros(5, np.float32)
    bad[2] = np.nan
    with pytest.raises(WireError, match=r"columns\.reward: 1 non-finite values"):
        decode_message(_fragment(reward=bad).encode(), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"201 rows, allowed 1\.\.200"):
        decode_message(_fragment(rows=201).encode(), (ExperienceFragment,), SPEC)


def test_packed_rows_that_cannot_be_split_are_refused():
    ok = _fragment().encode()
    with pytest.raises(WireError, match=r"experience\.columns: row width 20 leaves no action for obs_dim 13"):
        decode_message(_with_block(ok, np.zeros((5, 20), np.float32)), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"experience\.columns: shape \[175\] is not \[rows, width\]"):
        decode_message(_with_block(ok, np.zeros(175, np.float32)), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"experience\.columns\.obs_dim: 0 is not a positive int"):
        decode_message(_with_block(ok, np.zeros((5, 35), np.float32), obs_dim=0), (ExperienceFragment,), SPEC)
    env = msgpack.unpackb(ok, raw=False)
    env["b"]["columns"] = {k: encode_array(np.zeros(5, np.float32)) for k in COLUMNS}  # the old layout
    with pytest.raises(WireError, match=r"experience\.columns: expected packed rows"):
        decode_message(msgpack.packb(env, use_bin_type=True), (ExperienceFragment,), SPEC)


def test_a_column_of_another_dtype_is_refused_before_sending():
    with pytest.raises(WireError, match=r"columns\.action: float64 \(5, 6\), packed rows need float32"):
        _fragment(action=np.zeros((5, 6))).encode()


def test_integers_are_strict():
    with pytest.raises(WireError, match="batch_size"):
        decode_message(_raw("sample_request", {"batch_size": "32"}), (SampleRequest,), SPEC)
    with pytest.raises(WireError, match="have_version"):
        decode_message(_raw("weights_request", {"have_version": 1.5}), (WeightsRequest,), SPEC)
    with pytest.raises(WireError, match=r"batch_size: 0 not in 1\.\.1024"):
        decode_message(SampleRequest(batch_size=0).encode(), (SampleRequest,), SPEC)


def test_extra_fields_are_rejected():
    with pytest.raises(WireError, match="sample_request.extra"):
        decode_message(_raw("sample_request", {"batch_size": 8, "extra": 1}), (SampleRequest,), SPEC)


def test_peek_sender_reads_only_safe_senders():
    assert peek_sender(_fragment().encode()) == ("a.w0", "0123456789abcdef", 3)
    bad_sender = {"sender": "../x/*", "incarnation": "0123456789abcdef", "seq": 1}
    assert peek_sender(_raw("experience", bad_sender)) == (None, None, -1)
    bad_incarnation = {"sender": "a.w0", "incarnation": "**", "seq": 1}
    assert peek_sender(_raw("experience", bad_incarnation)) == (None, None, -1)
    assert peek_sender(b"garbage") == (None, None, -1)


# ---- the fast paths of the hot messages ---------------------------------------------------------------
def _hot_messages() -> list:
    rng = np.random.default_rng(3)
    c = random_columns(rng, 13, 6, 7)
    idx = np.arange(7, dtype=np.int64)
    return [
        ExperienceFragment(sender="a.w0", incarnation="0123456789abcdef", seq=9, worker=1, policy_version=-1,
                           columns=c),
        Ack(receiver="replay/0", incarnation="0123456789abcdef", accepted=[1, 2], rejected=[], deferred=[3],
            retry_after_ms=50),
        SampleRequest(batch_size=64),
        SampleBatch(shard_id=1, indices=idx, uids=idx + 100, weights=np.ones(7, np.float32),
                    source=np.zeros(7, np.uint8), columns=c),
        PriorityUpdate(shard_id=1, indices=idx, uids=idx + 100, priorities=np.full(7, 0.5, np.float32)),
    ]  # fmt: skip


def _same(a, b) -> None:
    assert type(a) is type(b) and a.model_fields_set == b.model_fields_set
    for name in type(a).model_fields:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, dict):
            assert x.keys() == y.keys()
            for k in x:
                assert x[k].dtype == y[k].dtype and np.array_equal(x[k], y[k]), name
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), name
        else:
            assert x == y and type(x) is type(y), name


@pytest.mark.parametrize("msg", _hot_messages(), ids=lambda m: m.KIND)
def test_a_hot_message_decodes_the_same_on_the_fast_path_and_through_pydantic(msg) -> None:
    _, body = decode_envelope(msg.encode())
    fast = type(msg).from_plain_body(body)
    assert fast is not None, "a plainly well-formed body takes the fast path"
    _same(fast, type(msg).model_validate(body))
    _same(decode_message(msg.encode(), (type(msg),), SPEC), fast)


def test_a_trusted_sample_batch_encodes_as_the_validated_one_and_needs_every_field() -> None:
    """SampleBatch.trusted (a shard's reply from its own storage) skips validation, never bytes."""
    validated = next(m for m in _hot_messages() if isinstance(m, SampleBatch))
    fields = {name: getattr(validated, name) for name in type(validated).model_fields}
    trusted = SampleBatch.trusted(**{**fields, "columns": pack_columns(validated.columns)})
    assert trusted.encode() == validated.encode()
    _same(decode_message(trusted.encode(), (SampleBatch,), SPEC), validated)
    fields.pop("source")
    with pytest.raises(TypeError, match="expected the fields"):
        SampleBatch.trusted(**fields)


@pytest.mark.parametrize(
    ("kind", "change"),
    [
        ("experience", {"seq": True}),  # bool is an int subclass: pydantic's strict int refuses it
        ("experience", {"worker": 1.0}),
        ("experience", {"sender": "../x"}),
        ("experience", {"extra": 1}),
        ("ack", {"accepted": [1, "2"]}),
        ("ack", {"rejected": [[4, "bad"]]}),  # rejections go through pydantic (pairs)
        ("sample_request", {"batch_size": "8"}),
        ("priority_update", {"shard_id": None}),
    ],
)
def test_a_body_that_is_not_plainly_well_formed_leaves_the_fast_path_to_pydantic(kind, change) -> None:
    msg = next(m for m in _hot_messages() if kind == m.KIND)
    _, body = decode_envelope(msg.encode())
    body.update(change)
    assert type(msg).from_plain_body(body) is None
    try:  # whatever pydantic decides is what decode_message gives
        expected = type(msg).model_validate(body)
    except Exception:
        expected = None
    payload = msgpack.packb({"v": WIRE_VERSION, "k": kind, "b": body}, use_bin_type=True)
    if expected is None:
        with pytest.raises(WireError):
            decode_message(payload, (type(msg),), SPEC)
    else:
        _same(decode_message(payload, (type(msg),), SPEC), expected)


def test_packed_rows_round_trip_as_views_of_one_block() -> None:
    c = empty_columns(13, 6, 4)
    values = {"obs": 3.0, "action": 0.5, "reward": 7.0, "next_obs": 4.0, "done": 1.0, "discount": 0.25}
    for k in COLUMNS:  # a value of its own per column, each in the range receivers accept
        c[k][:] = values[k]
    p = pack_columns(c)
    assert p.block.shape == (4, 35) and p.obs_dim == 13
    for k in COLUMNS:
        assert np.array_equal(p[k], c[k]) and np.shares_memory(p[k], p.block)
    assert pack_columns(p) is p
    msg = decode_message(_fragment(rows=4, **c).encode(), (ExperienceFragment,), SPEC)
    assert isinstance(msg.columns, PackedColumns)
    assert np.array_equal(msg.columns.block, p.block)


# ---- a fragment's send and insert paths (encode_fragment, decode_fragment) -------------
def _finite_fragment(rows: int = 6) -> ExperienceFragment:
    rng = np.random.default_rng(5)
    c = random_columns(rng, 13, 6, rows)
    return ExperienceFragment(
        sender="a.w0", incarnation="0123456789abcdef", seq=11, worker=2, policy_version=-1, columns=c
    )


@pytest.mark.parametrize("packed", [False, True])
def test_encode_rows_gives_the_bytes_of_the_encoded_message(packed: bool) -> None:
    msg = _finite_fragment()
    cols = pack_columns(msg.columns) if packed else dict(msg.columns)
    fast = encode_fragment("a.w0", "0123456789abcdef", 11, 2, -1, cols)
    assert fast == msg.encode()


@settings(max_examples=300)
@given(st.integers(-(2**63), 2**64 - 1), st.text(max_size=70000), st.integers(0, 70000))
def test_the_hand_written_msgpack_forms_are_msgpacks_own(v: int, text: str, n: int) -> None:
    assert mp_int(v) == msgpack.packb(v)
    assert mp_str(text) == msgpack.packb(text)
    assert mp_bin_header(n) + b"x" * n == msgpack.packb(b"x" * n, use_bin_type=True)


@settings(max_examples=100)
@given(
    st.from_regex(r"[A-Za-z0-9_.\-]{1,200}", fullmatch=True), st.from_regex(r"[0-9a-f]{16}", fullmatch=True),
    st.integers(0, 2**63 - 1), st.integers(0, 2**63 - 1), st.integers(-1, 2**63 - 1), st.integers(1, 200),
)  # fmt: skip
def test_encode_rows_gives_the_models_bytes_for_any_fields(
    sender: str, inc: str, seq: int, worker: int, pv: int, rows: int
) -> None:
    c = empty_columns(13, 6, rows)
    c["reward"][:] = np.arange(rows)
    msg = ExperienceFragment(
        sender=sender, incarnation=inc, seq=seq, worker=worker, policy_version=pv, columns=c
    )
    assert encode_fragment(sender, inc, seq, worker, pv, c) == msg.encode()


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (("a w0", "0123456789abcdef", 1, 0, 0), "experience.sender"),
        (("a.w0\n", "0123456789abcdef", 1, 0, 0), "experience.sender"),  # re's "$" would let it by
        (("a.w0", "0123456789ABCDEF", 1, 0, 0), "experience.sender"),
        (("a.w0", "0123456789abcdef", -1, 0, 0), "experience.seq"),
        (("a.w0", "0123456789abcdef", True, 0, 0), "experience.seq"),
        (("a.w0", "0123456789abcdef", 1, 0, -2), "experience.policy_version"),
    ],
)
def test_encode_rows_refuses_what_the_model_refuses(args: tuple, field: str) -> None:
    with pytest.raises(WireError, match=field.replace(".", r"\.")):
        encode_fragment(*args, _finite_fragment().columns)
    with pytest.raises(Exception):  # noqa: B017 (pydantic's ValidationError)
        ExperienceFragment(sender=args[0], incarnation=args[1], seq=args[2], worker=args[3],
                           policy_version=args[4], columns=_finite_fragment().columns)  # fmt: skip


@pytest.mark.parametrize(
    ("accepted", "rejected", "deferred", "retry"),
    [([], [], [], 0), ([1, 2, 2**40], [], [], 0), ([3], [(4, "experience.seq: bad")], [5, 6], 50)],
)
def test_ack_encode_fields_gives_the_models_bytes(accepted, rejected, deferred, retry) -> None:
    msg = Ack(receiver="replay/1", incarnation="0123456789abcdef", accepted=accepted, rejected=rejected,
              deferred=deferred, retry_after_ms=retry)  # fmt: skip
    fast = encode_ack("replay/1", "0123456789abcdef", accepted, rejected, deferred, retry)
    assert fast == msg.encode()
    assert decode_message(fast, (Ack,)) == msg


def test_decode_fragment_gives_what_decode_message_gives() -> None:
    msg = _finite_fragment()
    sender, inc, seq, rows, _ = decode_fragment(msg.encode(), SPEC)
    assert (sender, inc, seq) == ("a.w0", "0123456789abcdef", 11)
    assert rows.dtype == np.float32 and rows.shape == (6, 35)
    assert np.array_equal(rows, pack_columns(msg.columns).block)


def _variants() -> list[tuple[str, bytes]]:
    """Fragments that decode_fragment's fast path does not take: each must get decode_message's answer."""
    good = _finite_fragment()
    _, body = decode_envelope(good.encode())
    out = []
    for name, change in [
        ("newline in sender", {"sender": "a.w0\n"}),
        ("bool seq", {"seq": True}),
        ("float worker", {"worker": 1.0}),
        ("extra field", {"extra": 1}),
        ("policy_version -2", {"policy_version": -2}),
    ]:
        out.append((name, _raw("experience", {**body, **change})))
    cols = body["columns"]
    for name, change in [
        ("obs_dim of another run", {"obs_dim": 12}),
        ("float obs_dim", {"obs_dim": 13.0}),
        ("float64 rows", {"dtype": "float64", "data": np.zeros((6, 35)).tobytes()}),
        ("a float width", {"shape": [6, 35.0]}),
        ("too few bytes", {"data": cols["data"][:-4]}),
        ("too many rows", {"shape": [201, 35], "data": np.zeros((201, 35), np.float32).tobytes()}),
        ("no rows", {"shape": [0, 35], "data": b""}),
    ]:
        out.append((name, _raw("experience", {**body, "columns": {**cols, **change}})))
    nan = np.frombuffer(cols["data"], np.float32).copy()
    nan[40] = np.nan
    out.append(("a NaN", _raw("experience", {**body, "columns": {**cols, "data": nan.tobytes()}})))
    out.append(("another kind", SampleRequest(batch_size=4).encode()))
    out.append(("garbage", b"\x93garbage"))
    return out


@pytest.mark.parametrize(("name", "payload"), _variants(), ids=[n for n, _ in _variants()])
def test_decode_fragment_agrees_with_decode_message_off_its_fast_path(name: str, payload: bytes) -> None:
    try:
        expected = decode_message(payload, (ExperienceFragment,), SPEC)
    except WireError as e:
        with pytest.raises(WireError) as got:
            decode_fragment(payload, SPEC)
        assert str(got.value) == str(e)
        return
    sender, inc, seq, rows, _ = decode_fragment(payload, SPEC)
    assert (sender, inc, seq) == (expected.sender, expected.incarnation, expected.seq)
    assert np.array_equal(rows, pack_columns(expected.columns).block)


# ---- the learner's feeder's path for sample replies (decode_sample_reply) ---------------------------
def _finite_batch(rows: int = 7) -> SampleBatch:
    rng = np.random.default_rng(9)
    c = random_columns(rng, 13, 6, rows)
    return SampleBatch(
        shard_id=1, indices=np.arange(rows, dtype=np.int64) + 40, uids=np.arange(rows, dtype=np.int64) + 900,
        weights=rng.uniform(0.1, 1.0, rows).astype(np.float32), source=np.ones(rows, np.uint8),
        columns=pack_columns(c),
    )  # fmt: skip


def _same_batch(a: SampleBatch, b: SampleBatch) -> None:
    assert a.shard_id == b.shard_id
    for k in ("indices", "uids", "weights", "source"):
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert np.array_equal(pack_columns(a.columns).block, pack_columns(b.columns).block)
    assert a.columns["obs"].shape == b.columns["obs"].shape


def test_decode_sample_reply_gives_what_decode_message_gives() -> None:
    raw = _finite_batch().encode()
    got = decode_sample_reply(raw, SPEC)
    assert isinstance(got, SampleBatch)
    _same_batch(got, decode_message(raw, (SampleBatch,), SPEC))
    for other in (Empty(reason="shard is empty", retry_after_ms=5), ErrorReply(field="x", reason="y")):
        assert decode_sample_reply(other.encode(), SPEC) == other


def _batch_variants() -> list[tuple[str, bytes]]:
    """Replies that decode_sample_reply's fast path does not take: each must get decode_message's answer."""
    _, body = decode_envelope(_finite_batch().encode())
    out = [
        ("bool shard_id", _raw("sample_batch", {**body, "shard_id": True})),
        ("extra field", _raw("sample_batch", {**body, "extra": 1})),
        ("missing source", _raw("sample_batch", {k: v for k, v in body.items() if k != "source"})),
        (
            "int32 indices",
            _raw("sample_batch", {**body, "indices": encode_array(np.arange(7, dtype=np.int32))}),
        ),
        ("short uids", _raw("sample_batch", {**body, "uids": encode_array(np.arange(6, dtype=np.int64))})),
        ("2-D weights", _raw("sample_batch", {**body, "weights": encode_array(np.ones((7, 1), np.float32))})),
        (
            "NaN weight",
            _raw("sample_batch", {**body, "weights": encode_array(np.full(7, np.nan, np.float32))}),
        ),
        ("float64 source", _raw("sample_batch", {**body, "source": encode_array(np.zeros(7))})),
    ]
    cols = body["columns"]
    nan = np.frombuffer(cols["data"], np.float32).copy()
    nan[3] = np.inf
    for name, change in [
        ("obs_dim of another run", {"obs_dim": 12}),
        ("float64 rows", {"dtype": "float64", "data": np.zeros((7, 35)).tobytes()}),
        ("too few bytes", {"data": cols["data"][:-4]}),
        ("too many rows", {"shape": [1025, 35], "data": np.zeros((1025, 35), np.float32).tobytes()}),
        ("an inf", {"data": nan.tobytes()}),
    ]:
        out.append((name, _raw("sample_batch", {**body, "columns": {**cols, **change}})))
    out.append(("another kind", SampleRequest(batch_size=4).encode()))
    out.append(("garbage", b"\x93garbage"))
    return out


@pytest.mark.parametrize(("name", "payload"), _batch_variants(), ids=[n for n, _ in _batch_variants()])
def test_decode_sample_reply_agrees_with_decode_message_off_its_fast_path(name: str, payload: bytes) -> None:
    try:
        expected = decode_message(payload, (SampleBatch, Empty, ErrorReply), SPEC)
    except WireError as e:
        with pytest.raises(WireError) as got:
            decode_sample_reply(payload, SPEC)
        assert str(got.value) == str(e)
        return
    got = decode_sample_reply(payload, SPEC)
    assert isinstance(got, SampleBatch) and isinstance(expected, SampleBatch)
    _same_batch(got, expected)
