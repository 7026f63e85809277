"""The wire codec and message validation, without transport."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from shared.messages import (
    ExperienceFragment,
    RunSpec,
    SampleRequest,
    WeightsRequest,
    decode_message,
    peek_sender,
)
from shared.transitions import empty_columns
from shared.wire import WIRE_VERSION, WireError, decode_array, encode_array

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


def test_shape_dtype_and_finite_checks_name_the_column():
    with pytest.raises(WireError, match=r"columns\.obs: shape \(5, 12\) != expected \(5, 13\)"):
        decode_message(_fragment(obs=np.zeros((5, 12), np.float32)).encode(), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"columns\.action: dtype float64 != expected float32"):
        decode_message(_fragment(action=np.zeros((5, 6))).encode(), (ExperienceFragment,), SPEC)
    bad = np.zeros(5, np.float32)
    bad[2] = np.nan
    with pytest.raises(WireError, match=r"columns\.reward: 1 non-finite values"):
        decode_message(_fragment(reward=bad).encode(), (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=r"201 rows, allowed 1\.\.200"):
        decode_message(_fragment(rows=201).encode(), (ExperienceFragment,), SPEC)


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
