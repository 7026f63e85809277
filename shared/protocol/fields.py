"""The field types and checks the messages share: the run's shapes and limits (RunSpec), the sender and
incarnation patterns, the array and packed-rows field types, and the checks of transition columns.

shared/protocol/messages.py builds the messages from these; shared/protocol/fast_codecs.py, the hot
paths past pydantic, checks with the same functions so both accept the same values.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, BeforeValidator, ValidationInfo

from shared.protocol.stamps import NO_STAMP, STAMP_WIDTH
from shared.protocol.transitions import COLUMNS, PackedColumns, column_shapes, pack_columns, row_width
from shared.protocol.wire import WireError, decode_array, dtype_name, encode_array, plain_array


def _to_array(v: Any, info: ValidationInfo) -> np.ndarray:
    if isinstance(v, np.ndarray):
        return v
    return decode_array(v, info.field_name or "array")


def _to_columns(v: Any, info: ValidationInfo) -> dict[str, np.ndarray]:
    if not isinstance(v, dict):
        raise WireError(info.field_name or "columns", "expected a map of arrays")
    return {str(k): a if isinstance(a, np.ndarray) else decode_array(a, f"columns.{k}") for k, a in v.items()}


PACKED_KEYS = frozenset(("obs_dim", "dtype", "shape", "data"))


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
    if not isinstance(obj, dict) or obj.keys() != PACKED_KEYS:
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
SENDER_RE = re.compile(r"[A-Za-z0-9_.\-]{1,200}")
INCARNATION_RE = re.compile(r"[0-9a-f]{16}")
_ID_CACHE_MAX = 4096
_valid_ids_cache: set[tuple[str, str]] = set()


def valid_ids(sender: Any, incarnation: Any) -> bool:
    """`sender` and `incarnation` are strings of their patterns (the pairs seen valid are remembered:
    a shard hears the same few senders all the time, and two regex matches per message add up)."""
    if type(sender) is not str or type(incarnation) is not str:
        return False
    key = (sender, incarnation)
    if key in _valid_ids_cache:
        return True
    if SENDER_RE.fullmatch(sender) is None or INCARNATION_RE.fullmatch(incarnation) is None:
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


def check_shape(a: np.ndarray, field: str, shape: tuple[int, ...], dtype: str) -> None:
    name = dtype_name(a.dtype)
    if name != dtype:
        raise WireError(field, f"dtype {name} != expected {dtype}")
    if tuple(a.shape) != shape:
        raise WireError(field, f"shape {tuple(a.shape)} != expected {shape}")


def check_finite(a: np.ndarray, field: str) -> None:
    if a.dtype.kind == "f" and not np.isfinite(a).all():  # the method: np.all() adds ~5 us of Python
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise WireError(field, f"{bad} non-finite values (NaN or inf)")


_COLUMN_KEYS = frozenset(COLUMNS)


def plain_packed(obj: Any, copy: bool) -> PackedColumns | None:
    """Packed rows as PackedColumns (a read-only view of the payload unless `copy`), or None unless
    plainly well-formed (decode_packed then says what is wrong)."""
    if type(obj) is not dict or obj.keys() != PACKED_KEYS:
        return None
    obs_dim = obj["obs_dim"]
    if type(obs_dim) is not int or obs_dim < 1:
        return None
    block = plain_array({"dtype": obj["dtype"], "shape": obj["shape"], "data": obj["data"]})
    if block is None or block.ndim != 2 or block.shape[1] - 2 * obs_dim - 3 < 1:
        return None
    return PackedColumns(block.copy() if copy else block, obs_dim)


def construct(cls: type[BaseModel], values: dict[str, Any]) -> Any:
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


def check_stamps(stamps: np.ndarray, field: str, rows: int) -> None:
    """debug.integrity's row stamps: int64 [rows, 3], each (sender key, episode, step) or all NO_STAMP."""
    check_shape(stamps, field, (rows, STAMP_WIDTH), "int64")
    unstamped = (stamps == NO_STAMP).all(axis=1)
    if ((stamps < 0).any(axis=1) & ~unstamped).any():
        raise WireError(field, f"a stamp holds a negative value (only all {NO_STAMP}: not stamped)")


def plain_int(v: Any, lo: int, hi: int) -> bool:
    return type(v) is int and lo <= v < hi


_column_shapes = functools.lru_cache(maxsize=64)(column_shapes)


def _raise_first_non_finite(checked: list[tuple[str, np.ndarray]], field: str) -> None:
    for name, a in checked:
        check_finite(a, f"{field}.{name}")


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
            o, a = spec.obs_dim, spec.act_dim
            values = (
                ("obs", b[:, :o]),
                ("reward", b[:, o + a]),
                ("next_obs", b[:, o + a + 1 : o + a + 1 + o]),
            )
            _raise_out_of_range(b[:, o : o + a], b[:, -2], b[:, -1], field, values)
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
            check_shape(a, f"{field}.{name}", (rows, *tail), "float32")
        except WireError:
            _raise_first_non_finite(checked, field)  # an earlier column's NaN comes first
            raise
        checked.append((name, a))
    if not np.isfinite(np.concatenate([a.reshape(-1) for _, a in checked])).all():
        _raise_first_non_finite(checked, field)
    values = tuple((k, columns[k]) for k in ("obs", "reward", "next_obs"))
    _raise_out_of_range(
        columns["action"], columns["done"].reshape(-1), columns["discount"].reshape(-1), field, values
    )
    return rows


# The largest |value| of an observation, a next observation or an n-step reward that a receiver takes:
# finite is not plausible. Rows with rewards near float32's 3.4e38 were stored, and their |TD| gave them
# the top priority (issue 36). Robot tasks' forces, torques, positions and rewards sit far below it.
VALUE_MAX_ABS = 1e6


def out_of_range(action: np.ndarray, done: np.ndarray, discount: np.ndarray,
                 values: tuple[tuple[str, np.ndarray], ...] = ()) -> tuple[str, str] | None:  # fmt: skip
    """(column, reason) of the first transition column outside what der writes, else None: actions in
    the policy's units [-1, 1] (shared/actions.py), done 0 or 1, the n-step discount gamma^k in [0, 1],
    and each of `values` (obs, reward, next_obs) within +-VALUE_MAX_ABS. For finite values (NaN passes
    every comparison here)."""
    for name, a in values:
        if a.size and float(np.abs(a).max()) > VALUE_MAX_ABS:
            return name, f"values beyond the plausible +-{VALUE_MAX_ABS:g}"
    if (np.abs(action) > 1.0).any():
        return "action", "values outside [-1, 1] (actions are in the policy's units)"
    if ((done != 0.0) & (done != 1.0)).any():
        return "done", "values other than 0 and 1"
    if ((discount < 0.0) | (discount > 1.0)).any():
        return "discount", "values outside [0, 1]"
    return None


def _raise_out_of_range(action: np.ndarray, done: np.ndarray, discount: np.ndarray, field: str,
                        values: tuple[tuple[str, np.ndarray], ...] = ()) -> None:  # fmt: skip
    bad = out_of_range(action, done, discount, values)
    if bad is not None:
        raise WireError(f"{field}.{bad[0]}", bad[1])
