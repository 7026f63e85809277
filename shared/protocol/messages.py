"""Every message der sends, one class each: frozen, extra fields forbidden, versioned by the envelope.

`decode_message` turns bytes into a message (size, version, kind, schema); each message's
`check(spec)` then validates what depends on the run (obs/action dims, finite values, limits).
docs/protocol.md lists which key carries which message.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, ValidationError, ValidationInfo

from shared.protocol import fragment_layout as layout
from shared.protocol.stamps import NO_STAMP, STAMP_WIDTH
from shared.protocol.transitions import COLUMNS, PackedColumns, column_shapes, pack_columns, row_width
from shared.protocol.wire import (
    _ARRAY_KEYS,
    DEFAULT_MAX_PAYLOAD_BYTES,
    WIRE_VERSION,
    WireError,
    decode_array,
    decode_envelope,
    dtype_name,
    encode,
    encode_array,
    mp_bin_header,
    mp_int,
    mp_str,
    plain_array,
)


def _to_array(v: Any, info: ValidationInfo) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    return decode_array(v, info.field_name or "array")


def _to_columns(v: Any, info: ValidationInfo) -> dict[str, np.ndarray]:
    if not isinstance(v, dict):
        raise WireError(info.field_name or "columns", "expected a map of arrays")
    return {str(k): a if isinstance(a, np.ndarray) else decode_array(a, f"columns.{k}") for k, a in v.items()}


_PACKED_KEYS = frozenset(("obs_dim", "dtype", "shape", "data"))


def encode_packed(columns: dict[str, np.ndarray]) -> dict[str, Any]:
    """Transition columns on the wire: packed rows (shared.protocol.transitions) plus the obs width that
    splits them: {obs_dim, dtype, shape: [rows, width], data}."""
    try:
        p = pack_columns(columns)
    except ValueError as e:
        raise WireError("columns", str(e)) from None
    return {"obs_dim": p.obs_dim, **encode_array(p.block)}


def decode_packed(obj: Any, field: str = "columns") -> PackedColumns:
    """Inverse of encode_packed (a writable copy); the run-dependent checks are check_columns'."""
    if not isinstance(obj, dict) or obj.keys() != _PACKED_KEYS:
        raise WireError(field, "expected packed rows {obs_dim, dtype, shape, data}")
    obs_dim = obj["obs_dim"]
    if type(obs_dim) is not int or not 1 <= obs_dim < 2**31:
        raise WireError(f"{field}.obs_dim", f"{obs_dim!r} is not a positive int")
    block = decode_array({k: obj[k] for k in ("dtype", "shape", "data")}, field)
    if block.ndim != 2:
        raise WireError(field, f"shape {list(block.shape)} is not [rows, width]")
    if block.shape[1] - 2 * obs_dim - 3 < 1:
        raise WireError(
            field, f"row width {block.shape[1]} leaves no action for obs_dim {obs_dim} "
            "(width = 2 obs_dim + act_dim + 3)",
        )  # fmt: skip
    return PackedColumns(block, obs_dim)


def _to_packed(v: Any, info: ValidationInfo) -> dict[str, np.ndarray]:
    if isinstance(v, dict) and all(isinstance(a, np.ndarray) for a in v.values()):
        return v  # built here from arrays; packed when encoded
    return decode_packed(v, info.field_name or "columns")


Array = Annotated[Any, BeforeValidator(_to_array)]
Columns = Annotated[dict[str, Any], BeforeValidator(_to_columns)]
# Transition columns: a dict of the six arrays in Python, packed rows on the wire (encode_packed).
Packed = Annotated[dict[str, Any], BeforeValidator(_to_packed)]
SENDER_PATTERN = r"^[A-Za-z0-9_.\-]{1,200}$"
# A sender's incarnation: 16 hex digits drawn afresh at every start (shared.bus.session.new_incarnation), so
# sequence numbers that restart at 1 after a restart never collide with the previous life's.
INCARNATION_PATTERN = r"^[0-9a-f]{16}$"
# The fast paths' checks of the same patterns: fullmatch, because re's "$" also matches before a final
# newline (pydantic's patterns do not).
_SENDER = re.compile(r"[A-Za-z0-9_.\-]{1,200}")
_INCARNATION = re.compile(r"[0-9a-f]{16}")
_ID_CACHE_MAX = 4096
_valid_ids_cache: set[tuple[str, str]] = set()


def _valid_ids(sender: Any, incarnation: Any) -> bool:
    """`sender` and `incarnation` are strings of their patterns (the pairs seen valid are remembered:
    a shard hears the same few senders all the time, and two regex matches per message add up)."""
    if type(sender) is not str or type(incarnation) is not str:
        return False
    key = (sender, incarnation)
    if key in _valid_ids_cache:
        return True
    if _SENDER.fullmatch(sender) is None or _INCARNATION.fullmatch(incarnation) is None:
        return False
    if len(_valid_ids_cache) >= _ID_CACHE_MAX:
        _valid_ids_cache.clear()
    _valid_ids_cache.add(key)
    return True


@dataclass(frozen=True)
class RunSpec:
    """What a receiver checks messages against: the run's shapes and limits."""

    obs_dim: int
    act_dim: int
    max_fragment_rows: int = 10_000
    max_episode_steps: int = 100_000
    max_sample_batch: int = 65_536


def _check_shape(a: np.ndarray, field: str, shape: tuple[int, ...], dtype: str) -> None:
    name = dtype_name(a.dtype)
    if name != dtype:
        raise WireError(field, f"dtype {name} != expected {dtype}")
    if tuple(a.shape) != shape:
        raise WireError(field, f"shape {tuple(a.shape)} != expected {shape}")


def _check_finite(a: np.ndarray, field: str) -> None:
    if a.dtype.kind == "f" and not np.isfinite(a).all():  # the method: np.all() adds ~5 us of Python
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise WireError(field, f"{bad} non-finite values (NaN or inf)")


_COLUMN_KEYS = frozenset(COLUMNS)


def _plain_packed(obj: Any, copy: bool) -> PackedColumns | None:
    """Packed rows as PackedColumns (a read-only view of the payload unless `copy`), or None unless
    plainly well-formed (decode_packed then says what is wrong)."""
    if type(obj) is not dict or obj.keys() != _PACKED_KEYS:
        return None
    obs_dim = obj["obs_dim"]
    if type(obs_dim) is not int or obs_dim < 1:
        return None
    block = plain_array({"dtype": obj["dtype"], "shape": obj["shape"], "data": obj["data"]})
    if block is None or block.ndim != 2 or block.shape[1] - 2 * obs_dim - 3 < 1:
        return None
    return PackedColumns(block.copy() if copy else block, obs_dim)


def _construct(cls: type[BaseModel], values: dict[str, Any]) -> Any:
    """`cls.model_construct(**values)` for values that name every field, at a fifth of its cost (pydantic's
    own steps: the instance dict, the fields set, no extras or private attributes; no validation)."""
    m = cls.__new__(cls)
    object.__setattr__(m, "__dict__", values)
    fields_set = set(values)
    for name in getattr(cls, "_OMIT_IF_NONE", ()):  # left at its default, as pydantic would record it
        if values.get(name) is None:
            fields_set.discard(name)
    object.__setattr__(m, "__pydantic_fields_set__", fields_set)
    object.__setattr__(m, "__pydantic_extra__", None)
    object.__setattr__(m, "__pydantic_private__", None)
    return m


def _check_stamps(stamps: np.ndarray, field: str, rows: int) -> None:
    """debug.integrity's row stamps: int64 [rows, 3], each (sender key, episode, step) or all NO_STAMP."""
    _check_shape(stamps, field, (rows, STAMP_WIDTH), "int64")
    unstamped = (stamps == NO_STAMP).all(axis=1)
    if ((stamps < 0).any(axis=1) & ~unstamped).any():
        raise WireError(field, f"a stamp holds a negative value (only all {NO_STAMP}: not stamped)")


def _plain_int(v: Any, lo: int, hi: int) -> bool:
    return type(v) is int and lo <= v < hi


_column_shapes = functools.lru_cache(maxsize=64)(column_shapes)


def _raise_first_non_finite(checked: list[tuple[str, np.ndarray]], field: str) -> None:
    for name, a in checked:
        _check_finite(a, f"{field}.{name}")


def check_columns(columns: dict[str, np.ndarray], spec: RunSpec, field: str = "columns") -> int:
    """Validate transition columns against the spec; returns the row count.

    Column by column, each one's dtype and shape, then that it is finite; the first failure is raised.
    The finiteness of all six is checked in one numpy pass once every shape is known to be right (per
    column it cost ~3 us of call overhead each); which column failed is worked out only on failure, so
    the error is the one the column-by-column order gives.
    """
    if isinstance(columns, PackedColumns):  # packed rows: one shape check and one finiteness pass
        b = columns.block
        if (
            b.dtype == np.float32 and columns.obs_dim == spec.obs_dim
            and b.shape[1] == row_width(spec.obs_dim, spec.act_dim)
            and 1 <= b.shape[0] <= spec.max_fragment_rows and np.isfinite(b).all()
        ):  # fmt: skip
            _raise_out_of_range(b[:, spec.obs_dim : spec.obs_dim + spec.act_dim], b[:, -2], b[:, -1], field)
            return int(b.shape[0])
        # else: column by column below, to name the first column that is wrong
    if columns.keys() != _COLUMN_KEYS:
        raise WireError(field, f"keys {sorted(columns)} != expected {sorted(COLUMNS)}")
    rows = columns["reward"].shape[0] if columns["reward"].ndim == 1 else -1
    if not 1 <= rows <= spec.max_fragment_rows:
        raise WireError(f"{field}.reward", f"{rows} rows, allowed 1..{spec.max_fragment_rows}")
    checked: list[tuple[str, np.ndarray]] = []
    for name, tail in _column_shapes(spec.obs_dim, spec.act_dim).items():
        a = columns[name]
        try:
            _check_shape(a, f"{field}.{name}", (rows, *tail), "float32")
        except WireError:
            _raise_first_non_finite(checked, field)  # an earlier column's NaN comes first
            raise
        checked.append((name, a))
    if not np.isfinite(np.concatenate([a.reshape(-1) for _, a in checked])).all():
        _raise_first_non_finite(checked, field)
    _raise_out_of_range(
        columns["action"], columns["done"].reshape(-1), columns["discount"].reshape(-1), field
    )
    return rows


def out_of_range(action: np.ndarray, done: np.ndarray, discount: np.ndarray) -> tuple[str, str] | None:
    """(column, reason) of the first transition column outside what der writes, else None: actions in
    the policy's units [-1, 1] (shared/actions.py), done 0 or 1, the n-step discount gamma^k in [0, 1].
    For finite values (NaN passes every comparison here)."""
    if (np.abs(action) > 1.0).any():
        return "action", "values outside [-1, 1] (actions are in the policy's units)"
    if ((done != 0.0) & (done != 1.0)).any():
        return "done", "values other than 0 and 1"
    if ((discount < 0.0) | (discount > 1.0)).any():
        return "discount", "values outside [0, 1]"
    return None


def _raise_out_of_range(action: np.ndarray, done: np.ndarray, discount: np.ndarray, field: str) -> None:
    bad = out_of_range(action, done, discount)
    if bad is not None:
        raise WireError(f"{field}.{bad[0]}", bad[1])


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)
    KIND: ClassVar[str] = ""
    registry: ClassVar[dict[str, type[Message]]] = {}
    _PACKED_FIELDS: ClassVar[frozenset[str]] = frozenset()  # fields of type Packed
    # Optional fields left out of the encoding while None: a message without them has the bytes it had
    # before they existed (the hot paths' hand-written encoders and compiled parsers rely on it).
    _OMIT_IF_NONE: ClassVar[frozenset[str]] = frozenset()

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if cls.KIND:
            Message.registry[cls.KIND] = cls

    def check(self, spec: RunSpec) -> None:
        """Run-dependent validation; raises WireError."""

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        """The hot messages' fast path past pydantic: the message when `body` is plainly well-formed
        (exact keys, exact types, values in range), else None and pydantic validates it and words the
        error. It accepts a subset of what pydantic accepts, with the same result, so a message decodes
        the same either way (tests/unit/shared/test_wire.py checks both on the same bodies)."""
        return None

    def encode(self) -> bytes:
        body = {}
        for name in type(self).model_fields:
            v = getattr(self, name)
            if v is None and name in type(self)._OMIT_IF_NONE:
                continue
            if isinstance(v, np.ndarray):
                v = encode_array(v)
            elif name in type(self)._PACKED_FIELDS:
                v = encode_packed(v)
            elif isinstance(v, dict) and v and all(isinstance(x, np.ndarray) for x in v.values()):
                v = {k: encode_array(x) for k, x in v.items()}
            body[name] = v
        return encode(self.KIND, body)


def decode_message(
    payload: bytes,
    expect: tuple[type[Message], ...],
    spec: RunSpec | None = None,
    max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
) -> Message:
    """Decode and validate one message of one of the expected types; raises WireError."""
    kind, body = decode_envelope(payload, max_bytes)
    cls = Message.registry.get(kind)
    if cls is None:
        raise WireError("envelope.k", f"unknown kind {kind!r}")
    if cls not in expect:
        raise WireError(
            "envelope.k", f"kind {kind!r} not accepted here (expected {[c.KIND for c in expect]})"
        )
    msg = cls.from_plain_body(body)
    try:
        if msg is None:
            msg = cls.model_validate(body)
    except ValidationError as e:
        err = e.errors()[0]
        cause = (err.get("ctx") or {}).get("error")
        if isinstance(cause, WireError):  # raised by one of our validators: it names the field itself
            raise WireError(f"{kind}.{cause.field}", cause.reason) from None
        loc = ".".join(str(x) for x in err["loc"]) or kind
        raise WireError(f"{kind}.{loc}", err["msg"]) from None
    except WireError as e:
        raise WireError(f"{kind}.{e.field}", e.reason) from None
    if spec is not None:
        msg.check(spec)
    return msg


def peek_sender(payload: bytes) -> tuple[str | None, str | None, int]:
    """Best-effort (sender, incarnation, seq) of an acknowledged message that failed validation, to
    reject it; (None, None, -1) unless all three are well-formed (they name the key the reject goes to)."""
    try:
        _, body = decode_envelope(payload)
    except WireError:
        return None, None, -1
    sender, inc, seq = body.get("sender"), body.get("incarnation"), body.get("seq")
    if (
        isinstance(sender, str)
        and isinstance(inc, str)
        and type(seq) is int
        and _SENDER.fullmatch(sender)
        and _INCARNATION.fullmatch(inc)
    ):
        return sender, inc, seq
    return None, None, -1


# ---- experience: actor -> replay shard, acknowledged -------------------------------------------------
class ExperienceFragment(Message):
    """A fragment of n-step transitions from one actor worker (raw, unnormalised observations)."""

    KIND: ClassVar[str] = layout.KIND
    sender: str = Field(pattern=SENDER_PATTERN)
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    seq: StrictInt = Field(ge=0, lt=2**63)
    worker: int = Field(ge=0)
    policy_version: int = Field(ge=-1)
    columns: Packed
    # debug.integrity: (sender key, episode, step) of each row, int64 [rows, 3] (shared/protocol/stamps.py).
    stamps: Array | None = None
    _PACKED_FIELDS: ClassVar[frozenset[str]] = frozenset(("columns",))
    _OMIT_IF_NONE: ClassVar[frozenset[str]] = frozenset(("stamps",))

    def check(self, spec: RunSpec) -> None:
        rows = check_columns(self.columns, spec)
        if self.stamps is not None:
            _check_stamps(self.stamps, "experience.stamps", rows)

    _KEYS: ClassVar[frozenset[str]] = frozenset(layout.BODY_KEYS)

    @classmethod
    def _plain_header(cls, body: dict[str, Any]) -> bool:
        """The body has exactly the fields, and every one but `columns` is plainly well-formed."""
        return (
            body.keys() == cls._KEYS and _valid_ids(body["sender"], body["incarnation"])
            and _plain_int(body["seq"], 0, 2**63) and _plain_int(body["worker"], 0, 2**63)
            and _plain_int(body["policy_version"], -1, 2**63)
        )  # fmt: skip

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if not cls._plain_header(body):
            return None
        columns = _plain_packed(body["columns"], copy=False)  # the shard copies it into its rows
        if columns is None:
            return None
        values = {k: body[k] for k in ("sender", "incarnation", "seq", "worker", "policy_version")}
        return _construct(cls, {**values, "columns": columns, "stamps": None})  # in field order

    @classmethod
    def encode_rows(
        cls, sender: str, incarnation: str, seq: int, worker: int, policy_version: int,
        columns: dict[str, np.ndarray],
    ) -> bytes:  # fmt: skip
        """`cls(...).encode()`, the same bytes, without building the message: the workers' send path. The
        scalars are checked as the model checks them (a WireError names the field); the rows are
        packed (no copy when they are already) and go out without a copy of their own."""
        if not _valid_ids(sender, incarnation):
            raise WireError("experience.sender", f"{sender!r} / {incarnation!r} do not match their patterns")
        for name, v, lo in (("seq", seq, 0), ("worker", worker, 0), ("policy_version", policy_version, -1)):
            if not _plain_int(v, lo, 2**63):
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
    if type(cols) is not dict or cols.keys() != _PACKED_KEYS or cols["dtype"] != "float32":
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
    """Packed rows (the run's layout) all finite, their actions, done and discount in range."""
    o, a = spec.obs_dim, spec.act_dim
    if not np.isfinite(block).all():
        return False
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
    kind, body = decode_envelope(payload, max_bytes)
    if kind == "experience" and ExperienceFragment._plain_header(body):
        block = _plain_rows(body["columns"], spec, spec.max_fragment_rows)
        if block is not None and _rows_ok(block, spec):
            return body["sender"], body["incarnation"], body["seq"], block, None
    msg = decode_message(payload, (ExperienceFragment,), spec, max_bytes)
    assert isinstance(msg, ExperienceFragment)  # noqa: S101 (decode_message checked the kind)
    return msg.sender, msg.incarnation, msg.seq, pack_columns(msg.columns).block, msg.stamps


class Ack(Message):
    """Receipt for acknowledged messages of one sender incarnation: accepted sequence numbers and
    rejected ones with a reason. `receiver` names the service that stored them ("replay/1")."""

    KIND: ClassVar[str] = "ack"
    receiver: str
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    accepted: list[int]
    rejected: list[tuple[int, str]] = []
    # Not stored: the receiver is rate-limited (replay.samples_per_insert); resend after retry_after_ms.
    deferred: list[int] = []
    retry_after_ms: int = Field(0, ge=0, le=60_000)

    _KEYS: ClassVar[frozenset[str]] = frozenset(
        ("receiver", "incarnation", "accepted", "rejected", "deferred", "retry_after_ms")
    )

    @classmethod
    def encode_fields(
        cls, receiver: str, incarnation: str, accepted: list[int], rejected: list[tuple[int, str]],
        deferred: list[int], retry_after_ms: int,
    ) -> bytes:  # fmt: skip
        """`cls(...).encode()` without building the model: a shard's or the pool's own acks, of values it
        made itself (tests/unit/shared/test_wire.py checks the bytes are the same)."""
        return encode(cls.KIND, {
            "receiver": receiver, "incarnation": incarnation, "accepted": accepted,
            "rejected": rejected, "deferred": deferred, "retry_after_ms": retry_after_ms,
        })  # fmt: skip

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != cls._KEYS:
            return None
        receiver, inc, acc, rej, dfr, retry = (body[k] for k in (
            "receiver", "incarnation", "accepted", "rejected", "deferred", "retry_after_ms"))  # fmt: skip
        if not (
            type(receiver) is str and type(inc) is str and _INCARNATION.fullmatch(inc)
            and _plain_int(retry, 0, 60_001) and type(acc) is list and type(dfr) is list
            and type(rej) is list and not rej
            and all(type(x) is int for x in acc) and all(type(x) is int for x in dfr)
        ):  # fmt: skip
            return None  # (a rejection is rare: pydantic reads its (seq, reason) pairs)
        return _construct(cls, {
            "receiver": receiver, "incarnation": inc, "accepted": acc, "rejected": [], "deferred": dfr,
            "retry_after_ms": retry,
        })  # fmt: skip


# ---- episodes: actor -> pool, and pool -> shard -----------------------------------------------------
class EpisodeRecord(Message):
    """One whole episode with provenance; raw observations, actions in the policy's units [-1, 1]."""

    KIND: ClassVar[str] = "episode"
    sender: str = Field(pattern=SENDER_PATTERN)
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    seq: StrictInt = Field(ge=0, lt=2**63)
    actor_id: str
    worker: int = Field(ge=-1)
    episode_id: int
    policy_version: int
    seed: int
    source: str = "agent"
    obs: Array
    action: Array
    reward: Array
    terminated: bool
    truncated: bool
    success: bool
    # How the pool authenticated the sender when it admitted the episode (shared.security.session.provenance):
    # written by the pool, which replaces whatever a sender put here.
    provenance: str = Field("", max_length=32, pattern=r"^[a-z:+\-]*$")

    def check(self, spec: RunSpec) -> None:
        steps = self.reward.shape[0] if self.reward.ndim == 1 else -1
        if not 1 <= steps <= spec.max_episode_steps:
            raise WireError("episode.reward", f"{steps} steps, allowed 1..{spec.max_episode_steps}")
        _check_shape(self.obs, "episode.obs", (steps + 1, spec.obs_dim), "float32")
        _check_shape(self.action, "episode.action", (steps, spec.act_dim), "float32")
        _check_shape(self.reward, "episode.reward", (steps,), "float32")
        for name in ("obs", "action", "reward"):
            _check_finite(getattr(self, name), f"episode.{name}")
        if (np.abs(self.action) > 1.0).any():
            raise WireError("episode.action", "values outside [-1, 1] (actions are in the policy's units)")


class EpisodeRequest(Message):
    """Query to the pool: one episode chosen uniformly at random."""

    KIND: ClassVar[str] = "episode_request"


class Empty(Message):
    """Reply meaning: nothing to give yet (empty pool, weights not published)."""

    KIND: ClassVar[str] = "empty"
    reason: str = ""
    retry_after_ms: int = Field(0, ge=0, le=60_000)  # > 0: ask again after this long (rate-limited)


# ---- metrics: actor -> learner ----------------------------------------------------------------------
class EpisodeMetrics(Message):
    """Per-episode metrics plus the worker's observation-statistics delta (for the normaliser)."""

    KIND: ClassVar[str] = "episode_metrics"
    actor_id: str
    worker: int
    episode_id: int
    episode_return: float
    length: int = Field(ge=0)
    success: bool
    policy_version: int
    obs_count: int = Field(ge=0)
    obs_mean: Array
    obs_m2: Array

    def check(self, spec: RunSpec) -> None:
        if self.length > spec.max_episode_steps:
            raise WireError(
                "episode_metrics.length", f"{self.length} steps > the {spec.max_episode_steps} allowed"
            )
        if self.obs_count > self.length + 1:  # a worker counts the episode's observations: length + 1
            raise WireError(
                "episode_metrics.obs_count", f"{self.obs_count} observations in {self.length} steps"
            )
        if self.worker < 0 or self.policy_version < -1:
            bad = "worker" if self.worker < 0 else "policy_version"
            raise WireError(f"episode_metrics.{bad}", "must be >= 0 (policy_version >= -1)")
        _check_shape(self.obs_mean, "episode_metrics.obs_mean", (spec.obs_dim,), "float64")
        _check_shape(self.obs_m2, "episode_metrics.obs_m2", (spec.obs_dim,), "float64")
        _check_finite(self.obs_mean, "episode_metrics.obs_mean")
        _check_finite(self.obs_m2, "episode_metrics.obs_m2")
        if not np.isfinite(self.episode_return):
            raise WireError("episode_metrics.episode_return", "not finite")
        if (self.obs_m2 < 0).any():
            raise WireError("episode_metrics.obs_m2", "sums of squared deviations must be >= 0")


# ---- sampling: learner <-> shard ---------------------------------------------------------------------
class SampleRequest(Message):
    """Query to a shard: a prioritized batch of `batch_size` transitions."""

    KIND: ClassVar[str] = "sample_request"
    batch_size: StrictInt

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != {"batch_size"} or type(body["batch_size"]) is not int:
            return None
        return _construct(cls, {"batch_size": body["batch_size"]})

    def check(self, spec: RunSpec) -> None:
        if not 1 <= self.batch_size <= spec.max_sample_batch:
            raise WireError(
                "sample_request.batch_size", f"{self.batch_size} not in 1..{spec.max_sample_batch}"
            )


@functools.lru_cache(maxsize=64)
def _batch_spec(spec: RunSpec) -> RunSpec:
    """A batch's columns are checked as a fragment of up to max_sample_batch rows."""
    return RunSpec(spec.obs_dim, spec.act_dim, spec.max_sample_batch)


class SampleBatch(Message):
    """A shard's reply: transitions with their slots, uids, IS weights and sources."""

    KIND: ClassVar[str] = "sample_batch"
    shard_id: int
    indices: Array
    uids: Array
    weights: Array
    source: Array
    columns: Packed
    # debug.integrity: the stamp kept with each sampled slot, int64 [rows, 3] (shared/protocol/stamps.py).
    stamps: Array | None = None
    _PACKED_FIELDS: ClassVar[frozenset[str]] = frozenset(("columns",))
    _OMIT_IF_NONE: ClassVar[frozenset[str]] = frozenset(("stamps",))
    _KEYS: ClassVar[frozenset[str]] = frozenset(
        ("shard_id", "indices", "uids", "weights", "source", "columns")
    )

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != cls._KEYS or not _plain_int(body["shard_id"], -(2**63), 2**63):
            return None
        values: dict[str, Any] = {"shard_id": body["shard_id"]}
        for k in ("indices", "uids", "weights", "source"):  # copies: torch and numba want writable arrays
            a = plain_array(body[k], copy=True)
            if a is None:
                return None
            values[k] = a
        # A writable copy of the rows: the learner hands them to torch, which wants writable memory.
        values["columns"] = _plain_packed(body["columns"], copy=True)
        values["stamps"] = None
        return None if values["columns"] is None else _construct(cls, values)

    @classmethod
    def trusted(cls, stamps: np.ndarray | None = None, **values: Any) -> SampleBatch:
        """A batch built by a shard from its own storage, without validation: the receiver validates."""
        if values.keys() != cls._KEYS:
            raise TypeError(f"SampleBatch.trusted: expected the fields {sorted(cls._KEYS)}")
        return _construct(cls, {**values, "stamps": stamps})  # type: ignore[no-any-return]

    def check(self, spec: RunSpec) -> None:
        rows = check_columns(self.columns, _batch_spec(spec))
        _check_shape(self.indices, "sample_batch.indices", (rows,), "int64")
        _check_shape(self.uids, "sample_batch.uids", (rows,), "int64")
        _check_shape(self.weights, "sample_batch.weights", (rows,), "float32")
        _check_shape(self.source, "sample_batch.source", (rows,), "uint8")
        _check_finite(self.weights, "sample_batch.weights")
        if self.stamps is not None:
            _check_stamps(self.stamps, "sample_batch.stamps", rows)


# A SampleBatch's vectors: name, dtype, item size
_REPLY_ARRAYS = (
    ("indices", "int64", 8), ("uids", "int64", 8), ("weights", "float32", 4), ("source", "uint8", 1),
)  # fmt: skip


def _plain_vector(obj: Any, dtype: str, itemsize: int, n: int) -> np.ndarray | None:
    """A read-only view of a plainly well-formed 1-D array of `n` values of `dtype`, else None."""
    if type(obj) is not dict or obj.keys() != _ARRAY_KEYS or obj["dtype"] != dtype:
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
    kind, body = decode_envelope(payload, max_bytes)
    plain = body.keys() == SampleBatch._KEYS and _plain_int(body.get("shard_id"), -(2**63), 2**63)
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
                    return _construct(SampleBatch, {k: values[k] for k in SampleBatch.model_fields})
    return decode_message(payload, (SampleBatch, Empty, ErrorReply), spec, max_bytes)


class PriorityUpdate(Message):
    """New priorities (|TD error|) for sampled slots; ignored for slots rewritten since (uid mismatch)."""

    KIND: ClassVar[str] = "priority_update"
    shard_id: int
    indices: Array
    uids: Array
    priorities: Array

    _KEYS: ClassVar[frozenset[str]] = frozenset(("shard_id", "indices", "uids", "priorities"))

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != cls._KEYS or not _plain_int(body["shard_id"], -(2**63), 2**63):
            return None
        values: dict[str, Any] = {"shard_id": body["shard_id"]}
        for k in ("indices", "uids", "priorities"):  # copies: numba compiles read-only arrays apart
            a = plain_array(body[k], copy=True)
            if a is None:
                return None
            values[k] = a
        return _construct(cls, values)

    def check(self, spec: RunSpec) -> None:
        n = self.indices.shape[0] if self.indices.ndim == 1 else -1
        if not 1 <= n <= spec.max_sample_batch:
            raise WireError("priority_update.indices", f"{n} entries, allowed 1..{spec.max_sample_batch}")
        _check_shape(self.indices, "priority_update.indices", (n,), "int64")
        _check_shape(self.uids, "priority_update.uids", (n,), "int64")
        _check_shape(self.priorities, "priority_update.priorities", (n,), "float32")
        _check_finite(self.priorities, "priority_update.priorities")
        if np.any(self.priorities < 0):
            raise WireError("priority_update.priorities", "negative priorities")


# ---- weights: learner -> actors ----------------------------------------------------------------------
class WeightsRequest(Message):
    """Query to the learner: weights newer than `have_version` of the learner incarnation
    `have_incarnation` ("" and -1: none yet). The learner answers NotModified only when both are its own."""

    KIND: ClassVar[str] = "weights_request"
    have_version: StrictInt = -1
    have_incarnation: str = Field("", pattern=r"^([0-9a-f]{16})?$")


class Weights(Message):
    """Actor weights and the observation normaliser, with a version number that only grows within the
    learner's `incarnation` (drawn at each start of the learner process; a resumed learner is a new one)."""

    KIND: ClassVar[str] = "weights"
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    version: int
    arrays: Columns
    obs_count: int = Field(ge=0)
    obs_mean: Array
    obs_m2: Array
    obs_clip: float = Field(gt=0)

    MAX_VERSION: ClassVar[int] = 2**62

    def check(self, spec: RunSpec) -> None:
        if not 0 <= self.version < self.MAX_VERSION:
            raise WireError("weights.version", f"{self.version} not in 0..2**62-1")
        if not math.isfinite(self.obs_clip):
            raise WireError("weights.obs_clip", "not finite")
        for name in ("obs_mean", "obs_m2"):
            _check_shape(getattr(self, name), f"weights.{name}", (spec.obs_dim,), "float64")
            _check_finite(getattr(self, name), f"weights.{name}")
        if (self.obs_m2 < 0).any():
            raise WireError("weights.obs_m2", "sums of squared deviations must be >= 0")
        for name, a in self.arrays.items():
            if a.dtype.kind != "f":
                raise WireError(f"weights.arrays.{name}", f"dtype {dtype_name(a.dtype)} is not a float type")
            _check_finite(a, f"weights.arrays.{name}")


class NotModified(Message):
    """Reply to a WeightsRequest when the caller already has the latest version of this incarnation."""

    KIND: ClassVar[str] = "not_modified"
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    version: int


# ---- stats, progress, control -----------------------------------------------------------------------
class StatsRequest(Message):
    """Query to any service: its counters and state summary."""

    KIND: ClassVar[str] = "stats_request"


class Stats(Message):
    """A service's counters and state summary."""

    KIND: ClassVar[str] = "stats"
    role: str
    instance: str
    data: dict[str, Any]


class CheckpointRequest(Message):
    """Query to a shard or the pool: write a checkpoint now and answer when it is on disk."""

    KIND: ClassVar[str] = "checkpoint_request"


class CheckpointInfo(Message):
    """Reply to a CheckpointRequest: the file written, its generation, size and write time."""

    KIND: ClassVar[str] = "checkpoint_info"
    path: str
    generation: int
    bytes: int
    seconds: float


class Progress(Message):
    """One closed learner iteration (the same fields as a progress.csv row)."""

    KIND: ClassVar[str] = "progress"
    row: dict[str, Any]


class Done(Message):
    """The learner finished the run (stop rule met); services may stop."""

    KIND: ClassVar[str] = "done"
    reason: str
    run_dir: str


class ErrorReply(Message):
    """Reply to a query that was rejected: which field and why."""

    KIND: ClassVar[str] = "error"
    field: str
    reason: str
