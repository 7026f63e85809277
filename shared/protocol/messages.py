"""Every message der sends, one class each: frozen, extra fields forbidden, versioned by the envelope.

`decode_message` turns bytes into a message (size, version, kind, schema); each message's
`check(spec)` then validates what depends on the run (obs/action dims, finite values, limits).
docs/protocol.md lists which key carries which message.
"""

from __future__ import annotations

import functools
import math
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError

from shared.protocol import fragment_layout as layout
from shared.protocol.fields import (
    INCARNATION_PATTERN,
    INCARNATION_RE,
    SENDER_PATTERN,
    SENDER_RE,
    VALUE_MAX_ABS,
    Array,
    Columns,
    Packed,
    RunSpec,
    check_columns,
    check_finite,
    check_shape,
    check_stamps,
    construct,
    encode_packed,
    plain_int,
    plain_packed,
    valid_ids,
)
from shared.protocol.wire import (
    DEFAULT_MAX_ITEMS,
    DEFAULT_MAX_PAYLOAD_BYTES,
    WireError,
    decode_envelope,
    dtype_name,
    encode,
    encode_array,
    plain_array,
)

# Requests, receipts and control messages: a few fields each, so a few KiB would do; a payload of
# another kind sent to their receivers is refused at this size before it is unpacked.
SMALL_MESSAGE_BYTES = 64 * 1024
SMALL_MESSAGE_ITEMS = 1024


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)
    KIND: ClassVar[str] = ""
    registry: ClassVar[dict[str, type[Message]]] = {}
    _PACKED_FIELDS: ClassVar[frozenset[str]] = frozenset()  # fields of type Packed
    # Optional fields left out of the encoding while None: a message without them has the bytes it had
    # before they existed (the hot paths' hand-written encoders and compiled parsers rely on it).
    _OMIT_IF_NONE: ClassVar[frozenset[str]] = frozenset()
    # What decoding one payload of this kind may cost, checked before anything is unpacked: its bytes
    # (None: the bus's max_payload_bytes) and its msgpack items (shared/protocol/msgpack_bounds.py).
    MAX_BYTES: ClassVar[int | None] = None
    MAX_ITEMS: ClassVar[int] = DEFAULT_MAX_ITEMS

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
    kind, body = decode_envelope(payload, *decode_limits(expect, max_bytes))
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


@functools.lru_cache(maxsize=256)
def decode_limits(expect: tuple[type[Message], ...], max_bytes: int) -> tuple[int, int, str]:
    """(bytes, items, kinds) a payload expected to be one of `expect` may have: the largest of their
    limits, and never more bytes than the bus's `max_bytes`."""
    limit = max(max_bytes if c.MAX_BYTES is None else c.MAX_BYTES for c in expect)
    return min(limit, max_bytes), max(c.MAX_ITEMS for c in expect), "/".join(c.KIND for c in expect)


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
        and SENDER_RE.fullmatch(sender)
        and INCARNATION_RE.fullmatch(inc)
    ):
        return sender, inc, seq
    return None, None, -1


# ---- experience: actor -> replay shard, acknowledged -------------------------------------------------
class ExperienceFragment(Message):
    """A fragment of n-step transitions from one actor worker (raw, unnormalised observations)."""

    KIND: ClassVar[str] = layout.KIND
    MAX_ITEMS: ClassVar[int] = 4096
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
            check_stamps(self.stamps, "experience.stamps", rows)

    _KEYS: ClassVar[frozenset[str]] = frozenset(layout.BODY_KEYS)

    @classmethod
    def plain_header(cls, body: dict[str, Any]) -> bool:
        """The body has exactly the fields, and every one but `columns` is plainly well-formed."""
        return (
            body.keys() == cls._KEYS and valid_ids(body["sender"], body["incarnation"])
            and plain_int(body["seq"], 0, 2**63) and plain_int(body["worker"], 0, 2**63)
            and plain_int(body["policy_version"], -1, 2**63)
        )  # fmt: skip

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if not cls.plain_header(body):
            return None
        columns = plain_packed(body["columns"], copy=False)  # the shard copies it into its rows
        if columns is None:
            return None
        values = {k: body[k] for k in ("sender", "incarnation", "seq", "worker", "policy_version")}
        return construct(cls, {**values, "columns": columns, "stamps": None})  # in field order


class Ack(Message):
    """Receipt for acknowledged messages of one sender incarnation: accepted sequence numbers and
    rejected ones with a reason. `receiver` names the service that stored them ("replay/1")."""

    KIND: ClassVar[str] = "ack"
    MAX_BYTES: ClassVar[int | None] = 4 * 1024 * 1024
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
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != cls._KEYS:
            return None
        receiver, inc, acc, rej, dfr, retry = (body[k] for k in (
            "receiver", "incarnation", "accepted", "rejected", "deferred", "retry_after_ms"))  # fmt: skip
        if not (
            type(receiver) is str and type(inc) is str and INCARNATION_RE.fullmatch(inc)
            and plain_int(retry, 0, 60_001) and type(acc) is list and type(dfr) is list
            and type(rej) is list and not rej
            and all(type(x) is int for x in acc) and all(type(x) is int for x in dfr)
        ):  # fmt: skip
            return None  # (a rejection is rare: pydantic reads its (seq, reason) pairs)
        return construct(cls, {
            "receiver": receiver, "incarnation": inc, "accepted": acc, "rejected": [], "deferred": dfr,
            "retry_after_ms": retry,
        })  # fmt: skip


# ---- episodes: actor -> pool, and pool -> shard -----------------------------------------------------
class EpisodeRecord(Message):
    """One whole episode with provenance; raw observations, actions in the policy's units [-1, 1]."""

    KIND: ClassVar[str] = "episode"
    MAX_ITEMS: ClassVar[int] = 4096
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
        check_shape(self.obs, "episode.obs", (steps + 1, spec.obs_dim), "float32")
        check_shape(self.action, "episode.action", (steps, spec.act_dim), "float32")
        check_shape(self.reward, "episode.reward", (steps,), "float32")
        for name in ("obs", "action", "reward"):
            check_finite(getattr(self, name), f"episode.{name}")
        for name in ("obs", "reward"):
            if float(np.abs(getattr(self, name)).max()) > VALUE_MAX_ABS:
                raise WireError(f"episode.{name}", f"values beyond the plausible +-{VALUE_MAX_ABS:g}")
        if (np.abs(self.action) > 1.0).any():
            raise WireError("episode.action", "values outside [-1, 1] (actions are in the policy's units)")


class EpisodeRequest(Message):
    """Query to the pool: one episode chosen uniformly at random."""

    KIND: ClassVar[str] = "episode_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS


class Empty(Message):
    """Reply meaning: nothing to give yet (empty pool, weights not published)."""

    KIND: ClassVar[str] = "empty"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    reason: str = ""
    retry_after_ms: int = Field(0, ge=0, le=60_000)  # > 0: ask again after this long (rate-limited)


# ---- metrics: actor -> learner ----------------------------------------------------------------------
class EpisodeMetrics(Message):
    """Per-episode metrics plus the worker's observation-statistics delta (for the normaliser)."""

    KIND: ClassVar[str] = "episode_metrics"
    MAX_BYTES: ClassVar[int | None] = 1024 * 1024
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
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
        check_shape(self.obs_mean, "episode_metrics.obs_mean", (spec.obs_dim,), "float64")
        check_shape(self.obs_m2, "episode_metrics.obs_m2", (spec.obs_dim,), "float64")
        check_finite(self.obs_mean, "episode_metrics.obs_mean")
        check_finite(self.obs_m2, "episode_metrics.obs_m2")
        if not np.isfinite(self.episode_return):
            raise WireError("episode_metrics.episode_return", "not finite")
        if abs(self.episode_return) > VALUE_MAX_ABS * max(self.length, 1):
            raise WireError("episode_metrics.episode_return",
                            f"beyond the plausible +-{VALUE_MAX_ABS:g} a step")  # fmt: skip
        if float(np.abs(self.obs_mean).max()) > VALUE_MAX_ABS:
            raise WireError("episode_metrics.obs_mean", f"values beyond the plausible +-{VALUE_MAX_ABS:g}")
        if (self.obs_m2 < 0).any():
            raise WireError("episode_metrics.obs_m2", "sums of squared deviations must be >= 0")


# ---- sampling: learner <-> shard ---------------------------------------------------------------------
class SampleRequest(Message):
    """Query to a shard: a prioritized batch of `batch_size` transitions."""

    KIND: ClassVar[str] = "sample_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    batch_size: StrictInt

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != {"batch_size"} or type(body["batch_size"]) is not int:
            return None
        return construct(cls, {"batch_size": body["batch_size"]})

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
    MAX_ITEMS: ClassVar[int] = 4096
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
        if body.keys() != cls._KEYS or not plain_int(body["shard_id"], -(2**63), 2**63):
            return None
        values: dict[str, Any] = {"shard_id": body["shard_id"]}
        for k in ("indices", "uids", "weights", "source"):  # copies: torch and numba want writable arrays
            a = plain_array(body[k], copy=True)
            if a is None:
                return None
            values[k] = a
        # A writable copy of the rows: the learner hands them to torch, which wants writable memory.
        values["columns"] = plain_packed(body["columns"], copy=True)
        values["stamps"] = None
        return None if values["columns"] is None else construct(cls, values)

    @classmethod
    def trusted(cls, stamps: np.ndarray | None = None, **values: Any) -> SampleBatch:
        """A batch built by a shard from its own storage, without validation: the receiver validates."""
        if values.keys() != cls._KEYS:
            raise TypeError(f"SampleBatch.trusted: expected the fields {sorted(cls._KEYS)}")
        return construct(cls, {**values, "stamps": stamps})  # type: ignore[no-any-return]

    def check(self, spec: RunSpec) -> None:
        rows = check_columns(self.columns, _batch_spec(spec))
        check_shape(self.indices, "sample_batch.indices", (rows,), "int64")
        check_shape(self.uids, "sample_batch.uids", (rows,), "int64")
        check_shape(self.weights, "sample_batch.weights", (rows,), "float32")
        check_shape(self.source, "sample_batch.source", (rows,), "uint8")
        check_finite(self.weights, "sample_batch.weights")
        if self.stamps is not None:
            check_stamps(self.stamps, "sample_batch.stamps", rows)


class PriorityUpdate(Message):
    """New priorities (|TD error|) for sampled slots; ignored for slots rewritten since (uid mismatch)."""

    KIND: ClassVar[str] = "priority_update"
    MAX_ITEMS: ClassVar[int] = 4096
    shard_id: int
    indices: Array
    uids: Array
    priorities: Array

    _KEYS: ClassVar[frozenset[str]] = frozenset(("shard_id", "indices", "uids", "priorities"))

    @classmethod
    def from_plain_body(cls, body: dict[str, Any]) -> Message | None:
        if body.keys() != cls._KEYS or not plain_int(body["shard_id"], -(2**63), 2**63):
            return None
        values: dict[str, Any] = {"shard_id": body["shard_id"]}
        for k in ("indices", "uids", "priorities"):  # copies: numba compiles read-only arrays apart
            a = plain_array(body[k], copy=True)
            if a is None:
                return None
            values[k] = a
        return construct(cls, values)

    def check(self, spec: RunSpec) -> None:
        n = self.indices.shape[0] if self.indices.ndim == 1 else -1
        if not 1 <= n <= spec.max_sample_batch:
            raise WireError("priority_update.indices", f"{n} entries, allowed 1..{spec.max_sample_batch}")
        check_shape(self.indices, "priority_update.indices", (n,), "int64")
        check_shape(self.uids, "priority_update.uids", (n,), "int64")
        check_shape(self.priorities, "priority_update.priorities", (n,), "float32")
        check_finite(self.priorities, "priority_update.priorities")
        if np.any(self.priorities < 0):
            raise WireError("priority_update.priorities", "negative priorities")


# ---- worker slots: actors -> learner ------------------------------------------------------------------
MAX_WORKER_SLOTS = 4096  # global worker indices a run hands out, over every actor it has seen
MAX_ACTOR_WORKERS = 512  # workers of one actor (actor.workers' bound)
ACTOR_ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,59}$"  # key-safe; "<actor id>.w<i>" fits a liveliness key


class SlotsRequest(Message):
    """Query to the learner: the block of global worker indices of actor `actor_id`, which runs `workers`
    workers. The same actor id gets the same block again (a restarted actor keeps its indices)."""

    KIND: ClassVar[str] = "slots_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    actor_id: str = Field(pattern=ACTOR_ID_PATTERN)
    workers: StrictInt = Field(ge=1, le=MAX_ACTOR_WORKERS)


class Slots(Message):
    """The learner's answer: that actor's workers are the run's workers first .. first + count - 1."""

    KIND: ClassVar[str] = "slots"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    first: StrictInt = Field(ge=0, lt=MAX_WORKER_SLOTS)
    count: StrictInt = Field(ge=1, le=MAX_ACTOR_WORKERS)

    def check(self, spec: RunSpec) -> None:
        if self.first + self.count > MAX_WORKER_SLOTS:
            raise WireError("slots.first", f"block {self.first}+{self.count} past {MAX_WORKER_SLOTS} slots")


# ---- weights: learner -> actors ----------------------------------------------------------------------
class WeightsRequest(Message):
    """Query to the learner: weights newer than `have_version` of the learner incarnation
    `have_incarnation` ("" and -1: none yet). The learner answers NotModified only when both are its own."""

    KIND: ClassVar[str] = "weights_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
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
            check_shape(getattr(self, name), f"weights.{name}", (spec.obs_dim,), "float64")
            check_finite(getattr(self, name), f"weights.{name}")
        if (self.obs_m2 < 0).any():
            raise WireError("weights.obs_m2", "sums of squared deviations must be >= 0")
        for name, a in self.arrays.items():
            if a.dtype.kind != "f":
                raise WireError(f"weights.arrays.{name}", f"dtype {dtype_name(a.dtype)} is not a float type")
            check_finite(a, f"weights.arrays.{name}")


class NotModified(Message):
    """Reply to a WeightsRequest when the caller already has the latest version of this incarnation."""

    KIND: ClassVar[str] = "not_modified"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    incarnation: str = Field(pattern=INCARNATION_PATTERN)
    version: int


# ---- stats, progress, control -----------------------------------------------------------------------
class StatsRequest(Message):
    """Query to any service: its counters and state summary."""

    KIND: ClassVar[str] = "stats_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS


class Stats(Message):
    """A service's counters and state summary."""

    KIND: ClassVar[str] = "stats"
    MAX_BYTES: ClassVar[int | None] = 16 * 1024 * 1024
    MAX_ITEMS: ClassVar[int] = 1 << 18
    role: str
    instance: str
    data: dict[str, Any]


class CheckpointRequest(Message):
    """Query to a shard or the pool: write a checkpoint now and answer when it is on disk."""

    KIND: ClassVar[str] = "checkpoint_request"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS


class CheckpointInfo(Message):
    """Reply to a CheckpointRequest: the file written, its generation, size and write time."""

    KIND: ClassVar[str] = "checkpoint_info"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    path: str
    generation: int
    bytes: int
    seconds: float


class Progress(Message):
    """One closed learner iteration (the same fields as a progress.csv row)."""

    KIND: ClassVar[str] = "progress"
    MAX_BYTES: ClassVar[int | None] = 1024 * 1024
    MAX_ITEMS: ClassVar[int] = 1 << 14
    row: dict[str, Any]


class Done(Message):
    """The learner finished the run (stop rule met); services may stop."""

    KIND: ClassVar[str] = "done"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    reason: str
    run_dir: str


class ErrorReply(Message):
    """Reply to a query that was rejected: which field and why."""

    KIND: ClassVar[str] = "error"
    MAX_BYTES: ClassVar[int | None] = SMALL_MESSAGE_BYTES
    MAX_ITEMS: ClassVar[int] = SMALL_MESSAGE_ITEMS
    field: str
    reason: str
