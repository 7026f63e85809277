"""The hot paths' codecs: the same bytes and values as the messages' own encode and decode_message,
without building or validating a pydantic model on the way.

- `encode_fragment`: a worker's ExperienceFragment, written by hand in fragment_layout's order.
- `encode_ack`: a shard's or the pool's Ack of values it made itself.
- `decode_fragment`: a shard's insert path, the rows as a read-only view of the payload.
- `decode_sample_reply`: the learner's feeder's path for a shard's reply to a sample query.

Each accepts a subset of what decode_message accepts, with the same result; anything else goes
through decode_message, which names the field that is wrong (tests/unit/shared/test_wire.py checks
both on the same payloads).
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from shared.protocol import fragment_layout as layout
from shared.protocol.fields import (
    PACKED_KEYS,
    VALUE_MAX_ABS,
    RunSpec,
    construct,
    out_of_range,
    plain_int,
    valid_ids,
)
from shared.protocol.messages import (
    Ack,
    Empty,
    ErrorReply,
    ExperienceFragment,
    Message,
    SampleBatch,
    decode_limits,
    decode_message,
)
from shared.protocol.transitions import PackedColumns, pack_columns, row_width
from shared.protocol.wire import (
    ARRAY_KEYS,
    DEFAULT_MAX_PAYLOAD_BYTES,
    WIRE_VERSION,
    WireError,
    decode_envelope,
    encode,
    mp_bin_header,
    mp_int,
    mp_str,
)


def encode_fragment(
    sender: str, incarnation: str, seq: int, worker: int, policy_version: int, columns: dict[str, np.ndarray]
) -> bytes:
    """`ExperienceFragment(...).encode()`, the same bytes, without building the message: the workers'
    send path. The scalars are checked as the model checks them (a WireError names the field); the rows are
    packed (no copy when they are already) and go out without a copy of their own."""
    if not valid_ids(sender, incarnation):
        raise WireError("experience.sender", f"{sender!r} / {incarnation!r} do not match their patterns")
    for name, v, lo in (("seq", seq, 0), ("worker", worker, 0), ("policy_version", policy_version, -1)):
        if not plain_int(v, lo, 2**63):
            raise WireError(f"experience.{name}", f"{v!r} is not an int in [{lo}, 2**63)")
    try:
        p = pack_columns(columns)
    except ValueError as e:
        raise WireError("experience.columns", str(e)) from None
    b = p.block if p.block.flags.c_contiguous else np.ascontiguousarray(p.block)
    # msgpack's bytes for {v, k, b: {sender, ..., columns: {obs_dim, dtype, shape, data}}}, written by
    # hand (tests/unit/shared/test_wire.py checks them against msgpack.packb): a third of packb's time.
    rows, width = b.shape
    return b"".join((
        _fragment_head(sender, incarnation), mp_int(seq), _K_WORKER, mp_int(worker), _K_PV,
        mp_int(policy_version), _K_COLUMNS, mp_int(p.obs_dim), _K_DTYPE_SHAPE, mp_int(rows),
        mp_int(width), _K_DATA, mp_bin_header(b.nbytes), b.data,
    ))  # fmt: skip


# The fragment's bytes after its seq, in fragment_layout's order.
_K_WORKER, _K_PV = layout.KEY["worker"], layout.KEY["policy_version"]
_K_COLUMNS = layout.KEY["columns"] + bytes([layout.COLUMNS_MAP]) + layout.KEY["obs_dim"]  # obs_dim first
_K_DTYPE_SHAPE = layout.KEY["dtype"] + layout.DTYPE_BYTES + layout.KEY["shape"] + bytes([layout.SHAPE_ARRAY])
_K_DATA = layout.KEY["data"]


@functools.lru_cache(maxsize=4096)
def _fragment_head(sender: str, incarnation: str) -> bytes:
    """An ExperienceFragment's bytes up to its seq: the envelope {v, k, b: the body's map}, the ids."""
    k = layout.KEY
    return (
        bytes([layout.ENVELOPE_MAP]) + k["v"] + mp_int(WIRE_VERSION) + k["k"] + layout.KIND_BYTES + k["b"]
        + bytes([layout.BODY_MAP]) + k["sender"] + mp_str(sender) + k["incarnation"] + mp_str(incarnation)
        + k["seq"]
    )  # fmt: skip


def _plain_rows(cols: Any, spec: RunSpec, max_rows: int) -> np.ndarray | None:
    """The fast paths' packed rows: a read-only (rows, width) float32 view of a plainly well-formed block
    of the run's layout with 1..max_rows rows (not yet checked for finiteness), else None."""
    if type(cols) is not dict or cols.keys() != PACKED_KEYS or cols["dtype"] != "float32":
        return None
    obs_dim, shape, data = cols["obs_dim"], cols["shape"], cols["data"]
    width = row_width(spec.obs_dim, spec.act_dim)
    if (
        type(obs_dim) is int and obs_dim == spec.obs_dim and type(shape) is list and len(shape) == 2
        and type(shape[0]) is int and 1 <= shape[0] <= max_rows
        and type(shape[1]) is int and shape[1] == width
        and type(data) is bytes and len(data) == 4 * width * shape[0]
    ):  # fmt: skip
        return np.frombuffer(data, np.float32).reshape(shape[0], width)
    return None


def _rows_ok(block: np.ndarray, spec: RunSpec) -> bool:
    """Packed rows (the run's layout) all finite and plausible, their actions, done and discount in range."""
    o, a = spec.obs_dim, spec.act_dim
    if not np.isfinite(block).all() or float(np.abs(block).max()) > VALUE_MAX_ABS:
        return False  # the slow path names the column
    return out_of_range(block[:, o : o + a], block[:, -2], block[:, -1]) is None


def decode_fragment(
    payload: bytes, spec: RunSpec, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES
) -> tuple[str, str, int, np.ndarray, np.ndarray | None]:
    """An ExperienceFragment's (sender, incarnation, seq, packed rows, stamps or None): a shard's insert
    path.

    It accepts what `decode_message(payload, (ExperienceFragment,), spec, max_bytes)` accepts, with the
    same values, without building the message; the rows are a read-only view of the payload, of the
    run's row layout, finite and in range (out_of_range). Anything not plainly well-formed goes through
    decode_message, which raises the WireError naming the field (tests/unit/shared/test_wire.py checks that
    both agree)."""
    kind, body = decode_envelope(payload, *decode_limits((ExperienceFragment,), max_bytes))
    if kind == "experience" and ExperienceFragment.plain_header(body):
        block = _plain_rows(body["columns"], spec, spec.max_fragment_rows)
        if block is not None and _rows_ok(block, spec):
            return body["sender"], body["incarnation"], body["seq"], block, None
    msg = decode_message(payload, (ExperienceFragment,), spec, max_bytes)
    assert isinstance(msg, ExperienceFragment)  # noqa: S101 (decode_message checked the kind)
    return msg.sender, msg.incarnation, msg.seq, pack_columns(msg.columns).block, msg.stamps


def encode_ack(
    receiver: str, incarnation: str, accepted: list[int], rejected: list[tuple[int, str]],
    deferred: list[int], retry_after_ms: int,
) -> bytes:  # fmt: skip
    """`Ack(...).encode()` without building the model: a shard's or the pool's own acks, of values it
    made itself (tests/unit/shared/test_wire.py checks the bytes are the same)."""
    return encode(Ack.KIND, {
        "receiver": receiver, "incarnation": incarnation, "accepted": accepted,
        "rejected": rejected, "deferred": deferred, "retry_after_ms": retry_after_ms,
    })  # fmt: skip


# A SampleBatch's vectors: name, dtype, item size
_REPLY_ARRAYS = (
    ("indices", "int64", 8), ("uids", "int64", 8), ("weights", "float32", 4), ("source", "uint8", 1),
)  # fmt: skip


def _plain_vector(obj: Any, dtype: str, itemsize: int, n: int) -> np.ndarray | None:
    """A read-only view of a plainly well-formed 1-D array of `n` values of `dtype`, else None."""
    if type(obj) is not dict or obj.keys() != ARRAY_KEYS or obj["dtype"] != dtype:
        return None
    shape, data = obj["shape"], obj["data"]
    if type(shape) is not list or len(shape) != 1 or shape[0] != n or type(shape[0]) is not int:
        return None
    if type(data) is not bytes or len(data) != n * itemsize:
        return None
    return np.frombuffer(data, dtype)


def decode_sample_reply(payload: bytes, spec: RunSpec, max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> Message:
    """A shard's reply to a sample query (SampleBatch, Empty or ErrorReply): the learner's feeder's path.

    It accepts what `decode_message(payload, (SampleBatch, Empty, ErrorReply), spec, max_bytes)` accepts,
    with the same values, but a SampleBatch's arrays and rows are read-only views of the payload (the
    feeder copies them into its slots), not copies. Anything not plainly well-formed goes through
    decode_message, which raises the WireError naming the field (tests/unit/shared/test_wire.py checks
    both)."""
    kind, body = decode_envelope(payload, *decode_limits((SampleBatch, Empty, ErrorReply), max_bytes))
    plain = body.keys() == SampleBatch._KEYS and plain_int(body.get("shard_id"), -(2**63), 2**63)
    if kind == "sample_batch" and plain:
        block = _plain_rows(body["columns"], spec, spec.max_sample_batch)
        if block is not None:
            values: dict[str, Any] = {"shard_id": body["shard_id"]}
            for name, dtype, size in _REPLY_ARRAYS:
                a = _plain_vector(body[name], dtype, size, block.shape[0])
                if a is None:
                    break
                values[name] = a
            else:
                if _rows_ok(block, spec) and np.isfinite(values["weights"]).all():
                    values["columns"] = PackedColumns(block, spec.obs_dim)
                    values["stamps"] = None
                    return construct(SampleBatch, {k: values[k] for k in SampleBatch.model_fields})
    return decode_message(payload, (SampleBatch, Empty, ErrorReply), spec, max_bytes)
