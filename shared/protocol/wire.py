"""Wire codec: a versioned msgpack envelope {v, k, b}; arrays travel as {dtype, shape, data}.

Every receiver calls `decode`, which checks the size limit, the version, the kind and the body's
schema before anything is used; semantic checks against the run's spec (obs/action dims, finite
values) live on the message classes in shared/protocol/messages.py.
"""

from __future__ import annotations

import struct
from typing import Any

import msgpack
import numpy as np

from shared.protocol.msgpack_bounds import BoundsError, NotMsgpack, count_items

# 2: acknowledged messages and acks carry the sender's incarnation (issue 7).
# 3: transition columns travel as packed rows, one float32 block (shared.protocol.transitions.PackedColumns).
# 4: weights and not_modified carry the learner's incarnation, weights_request the one held (issue 8).
WIRE_VERSION = 4
DEFAULT_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
# msgpack items (every value, map keys included) one payload may unpack to, unless its kind says
# otherwise (Message.MAX_ITEMS): 65,536 items are at most a few MiB of Python objects.
DEFAULT_MAX_ITEMS = 65_536
MAX_DEPTH = 32  # nesting of a walked payload; der's deepest message (a service's stats) has about 6 levels
ALLOWED_DTYPES = ("float32", "float64", "int64", "int32", "uint8", "bool")
# Native dtype objects by name and back: `np.dtype(name)` and `dtype.name` are Python-level in numpy and
# cost more than the rest of a small array's codec (decoding a 50-row fragment took 3x as long with them).
_DTYPES = {name: np.dtype(name) for name in ALLOWED_DTYPES}
_NAMES = {dt: name for name, dt in _DTYPES.items()}
ARRAY_KEYS = frozenset(("dtype", "shape", "data"))
_ENVELOPE_KEYS = frozenset(("v", "k", "b"))


def dtype_name(dt: np.dtype) -> str:
    """`dt.name`, looked up for the native allowed dtypes (any other dtype falls back to `dt.name`)."""
    name = _NAMES.get(dt)
    return dt.name if name is None else name


class WireError(ValueError):
    """A message that cannot be accepted; `field` names what was wrong."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """Column codec: dtype name, shape and the raw C-order bytes."""
    a = np.ascontiguousarray(a)
    name = dtype_name(a.dtype)
    if name not in ALLOWED_DTYPES:
        raise WireError("array.dtype", f"{name} not in {ALLOWED_DTYPES}")
    return {"dtype": name, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(obj: Any, field: str) -> np.ndarray:
    """Inverse of encode_array, validating dtype, shape and byte length."""
    if not isinstance(obj, dict) or obj.keys() != ARRAY_KEYS:
        raise WireError(field, "expected an array {dtype, shape, data}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if dtype not in ALLOWED_DTYPES:
        raise WireError(f"{field}.dtype", f"{dtype!r} not in {ALLOWED_DTYPES}")
    if not isinstance(shape, list):
        raise WireError(f"{field}.shape", f"{shape!r} is not a list of non-negative ints")
    count = 1  # exact (Python ints): a product cannot wrap round to a plausible byte count
    for s in shape:
        if not isinstance(s, int) or not 0 <= s < 2**31:
            raise WireError(f"{field}.shape", f"{shape!r} is not a list of non-negative ints")
        count *= s
    if not isinstance(data, bytes):
        raise WireError(f"{field}.data", "expected bytes")
    dt = _DTYPES[dtype]
    expected = count * dt.itemsize
    if expected != len(data):
        raise WireError(f"{field}.data", f"{len(data)} bytes, shape {shape} of {dtype} needs {expected}")
    # Copy so the array owns writable memory independent of the payload buffer.
    return np.frombuffer(data, dtype=dt).reshape(shape).copy()


def plain_array(obj: Any, copy: bool = False) -> np.ndarray | None:
    """decode_array's fast path: a read-only view of the bytes (a writable copy with `copy`) when `obj`
    is plainly well-formed (exact types, the right byte count), else None and decode_array says what is
    wrong. A view keeps the payload alive."""
    if type(obj) is not dict or obj.keys() != ARRAY_KEYS:
        return None
    dt = _DTYPES.get(obj["dtype"]) if type(obj["dtype"]) is str else None
    shape, data = obj["shape"], obj["data"]
    if dt is None or type(shape) is not list or type(data) is not bytes:
        return None
    count = 1
    for d in shape:
        if type(d) is not int or not 0 <= d < 2**31:
            return None
        count *= d
    if count * dt.itemsize != len(data):
        return None
    a = np.frombuffer(data, dtype=dt).reshape(shape)
    return a.copy() if copy else a


# ---- msgpack's own bytes for a few values, for encoders that write a known layout by hand --------------
# msgpack.packb writes each int, str and bin in its shortest form; these give the very same bytes.
_U8, _U16, _U32, _U64 = struct.Struct(">BB"), struct.Struct(">BH"), struct.Struct(">BI"), struct.Struct(">BQ")
_I8, _I16, _I32, _I64 = struct.Struct(">Bb"), struct.Struct(">Bh"), struct.Struct(">Bi"), struct.Struct(">Bq")
_SMALL_INTS = [bytes([i]) for i in range(128)]


def mp_int(v: int) -> bytes:
    """msgpack.packb(v) for an int in [-2**63, 2**64)."""
    if 0 <= v < 128:
        return _SMALL_INTS[v]
    if v >= 0:
        if v < 1 << 8:
            return _U8.pack(0xCC, v)
        if v < 1 << 16:
            return _U16.pack(0xCD, v)
        if v < 1 << 32:
            return _U32.pack(0xCE, v)
        return _U64.pack(0xCF, v)
    if v >= -32:
        return bytes([v & 0xFF])
    if v >= -(1 << 7):
        return _I8.pack(0xD0, v)
    if v >= -(1 << 15):
        return _I16.pack(0xD1, v)
    if v >= -(1 << 31):
        return _I32.pack(0xD2, v)
    return _I64.pack(0xD3, v)


def mp_str(s: str) -> bytes:
    """msgpack.packb(s) for a str."""
    b = s.encode()
    n = len(b)
    if n < 32:
        return bytes([0xA0 | n]) + b
    if n < 1 << 8:
        return _U8.pack(0xD9, n) + b
    if n < 1 << 16:
        return _U16.pack(0xDA, n) + b
    return _U32.pack(0xDB, n) + b


def mp_bin_header(n: int) -> bytes:
    """The header msgpack.packb(b, use_bin_type=True) writes before n bytes of b."""
    if n < 1 << 8:
        return _U8.pack(0xC4, n)
    if n < 1 << 16:
        return _U16.pack(0xC5, n)
    return _U32.pack(0xC6, n)


def encode(kind: str, body: dict[str, Any]) -> bytes:
    """Pack one message into its envelope."""
    return msgpack.packb({"v": WIRE_VERSION, "k": kind, "b": body}, use_bin_type=True)


def decode_envelope(
    payload: bytes,
    max_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES,
    max_items: int = DEFAULT_MAX_ITEMS,
    what: str = "",
) -> tuple[str, dict]:
    """Size, structure, msgpack, version and envelope checks; returns (kind, body).

    The payload is refused before anything is unpacked when it has more than `max_bytes` bytes or
    more than `max_items` msgpack items (shared/protocol/msgpack_bounds.py): the memory its decoding
    can take is bounded by the limits of the kinds the receiver expects (`what` names them). A payload
    of no more bytes than `max_items` is not walked (it cannot hold more items); its nesting is bounded
    by msgpack's own stack (1,024 levels) instead of MAX_DEPTH."""
    of = f" for {what}" if what else ""
    if len(payload) > max_bytes:
        raise WireError("payload", f"{len(payload)} bytes exceeds the limit of {max_bytes} bytes{of}")
    try:
        if len(payload) > max_items:  # fewer bytes cannot hold more items (each takes one at least)
            count_items(payload, max_items, MAX_DEPTH)
    except BoundsError as e:
        raise WireError("payload", f"{e} (the limit{of} is {max_items} items, {MAX_DEPTH} levels)") from None
    except NotMsgpack as e:
        raise WireError("payload", f"not valid msgpack ({e})") from None
    try:
        n = len(payload)
        env = msgpack.unpackb(
            payload, raw=False, strict_map_key=True, max_str_len=n, max_bin_len=n,
            max_array_len=max_items, max_map_len=max_items, max_ext_len=0,
        )  # fmt: skip
    except Exception as e:  # msgpack raises several unrelated types for bad input
        raise WireError("payload", f"not valid msgpack ({type(e).__name__}: {e})") from None
    if type(env) is not dict or not env.keys() >= _ENVELOPE_KEYS:
        raise WireError("envelope", "expected a map with keys v, k, b")
    if type(env["v"]) is not int or env["v"] != WIRE_VERSION:  # True and 1.0 are not version 1
        raise WireError(
            "envelope.v", f"version {env['v']!r} is not supported (this build speaks {WIRE_VERSION})"
        )
    if not isinstance(env["k"], str):
        raise WireError("envelope.k", "kind must be a string")
    if not isinstance(env["b"], dict):
        raise WireError("envelope.b", "body must be a map")
    return env["k"], env["b"]
