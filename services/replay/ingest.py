"""A shard's insert path for a burst of ExperienceFragments: one compiled pass reads them all.

`shared.protocol.fast_codecs.decode_fragment` costs a shard ~6 us of Python per fragment (msgpack builds the
body's dicts and a bytes copy of the rows, then ~20 checks and two numpy views), and its numpy calls release
the GIL, which the Zenoh callback thread then takes while the shard waits. In `bench/bench_wire.py` a
shard's main thread spent 28-40 us per fragment with it, and 15-25 us with this path
(docs/benchmarks.md, the data plane; docs/benchmarks-history.md, eighth pass). Here a burst's
payloads are joined into one buffer and a compiled parser reads each against the exact bytes
`encode_fragment` writes (the layout both take from shared/protocol/fragment_layout.py;
any int width msgpack allows), checks every field as the model does (ids of their patterns, ints in
range, the run's row layout, 1..max_fragment_rows rows, all finite, actions, done and discount in
range) and gives the offsets of its rows in the buffer, which the shard then copies into its ring in one
more compiled pass (ReplayShard.add_from_buffer).

A payload that does not have that form is not judged here: the caller hands it to `decode_fragment`,
which accepts what `decode_message` accepts and raises the WireError naming the field otherwise. So
this path can only take a strict subset of what the general one takes, with the same values
(tests/unit/replay/test_ingest.py checks both on canonical, reordered, re-encoded and corrupted payloads).
"""

from __future__ import annotations

import numpy as np

from shared.compiled import jit
from shared.protocol import fragment_layout as layout
from shared.protocol.fast_codecs import encode_fragment
from shared.protocol.fields import VALUE_MAX_ABS
from shared.protocol.messages import RunSpec
from shared.protocol.transitions import row_width
from shared.protocol.wire import WIRE_VERSION

# Columns of the parser's output, one row per payload.
OK, SEQ, ROWS, DATA, SENDER, SENDER_LEN, INC, INC_LEN = range(8)
_FIELDS = 8
PLAIN = 1  # OK: the payload is a plain, valid fragment; 0: not judged here (use decode_fragment)


def _key(name: str) -> np.ndarray:
    """A map key's msgpack bytes (shared/protocol/fragment_layout.py) as the parser matches them."""
    return np.frombuffer(layout.KEY[name], np.uint8)


# The template, in the order encode_rows writes it: an envelope {v, k, b}, then the body's fields.
_K_V, _K_K, _K_B = _key("v"), _key("k"), _key("b")
_KIND = np.frombuffer(layout.KIND_BYTES, np.uint8)
_K_SENDER, _K_INC, _K_SEQ = _key("sender"), _key("incarnation"), _key("seq")
_K_WORKER, _K_PV, _K_COLUMNS = _key("worker"), _key("policy_version"), _key("columns")
_K_OBS, _K_DTYPE, _K_SHAPE, _K_DATA = _key("obs_dim"), _key("dtype"), _key("shape"), _key("data")
_FLOAT32 = np.frombuffer(layout.DTYPE_BYTES, np.uint8)
_TEMPLATE = (_K_V, _K_K, _K_B, _KIND, _K_SENDER, _K_INC, _K_SEQ, _K_WORKER, _K_PV, _K_COLUMNS,
             _K_OBS, _K_DTYPE, _K_SHAPE, _K_DATA, _FLOAT32)  # fmt: skip
_ENVELOPE_MAP, _BODY_MAP = layout.ENVELOPE_MAP, layout.BODY_MAP
_COLUMNS_MAP, _SHAPE_ARRAY = layout.COLUMNS_MAP, layout.SHAPE_ARRAY


@jit
def _match(buf, pos, end, lit):  # pragma: no cover - compiled
    """pos after `lit` when buf[pos:] starts with it, else -1."""
    n = lit.size
    if pos < 0 or pos + n > end:
        return -1
    for i in range(n):
        if buf[pos + i] != lit[i]:
            return -1
    return pos + n


@jit
def _uint(buf, pos, end, nbytes):  # pragma: no cover - compiled
    """A big-endian unsigned int of nbytes at pos; -1 when it is past end or >= 2**63."""
    if pos + nbytes > end:
        return -1
    v = np.int64(0)
    for i in range(nbytes):
        b = np.int64(buf[pos + i])
        if i == 0 and nbytes == 8 and b >= 128:
            return -1
        v = (v << 8) | b
    return v


@jit
def _int(buf, pos, end, lo):  # pragma: no cover - compiled
    """A msgpack int at pos, any width: (value, next pos), or (0, -1) when it is no int, below lo or
    >= 2**63 (what shared.protocol.fields.plain_int refuses)."""
    if pos < 0 or pos >= end:
        return 0, -1
    t = np.int64(buf[pos])
    if t <= 0x7F:  # positive fixint
        v, n = t, 0
    elif t >= 0xE0:  # negative fixint
        v, n = t - 256, 0
    elif 0xCC <= t <= 0xCF:  # uint 8/16/32/64
        n = 1 << (t - 0xCC)
        v = _uint(buf, pos + 1, end, n)
        if v < 0:
            return 0, -1
    elif 0xD0 <= t <= 0xD3:  # int 8/16/32/64 (two's complement)
        n = 1 << (t - 0xD0)
        if pos + 1 + n > end:
            return 0, -1
        v = np.int64(0)
        for i in range(n):
            v = (v << 8) | np.int64(buf[pos + 1 + i])
        if n < 8 and v >= (np.int64(1) << (8 * n - 1)):
            v -= np.int64(1) << (8 * n)
    else:
        return 0, -1
    if v < lo:
        return 0, -1
    return v, pos + 1 + n


@jit
def _str(buf, pos, end):  # pragma: no cover - compiled
    """A msgpack str at pos: (start of its bytes, length), or (-1, 0)."""
    if pos < 0 or pos >= end:
        return -1, 0
    t = buf[pos]
    if 0xA0 <= t <= 0xBF:
        start, n = pos + 1, np.int64(t & 0x1F)
    elif t == 0xD9:
        if pos + 2 > end:
            return -1, 0
        start, n = pos + 2, np.int64(buf[pos + 1])
    elif t == 0xDA:
        if pos + 3 > end:
            return -1, 0
        start, n = pos + 3, (np.int64(buf[pos + 1]) << 8) | np.int64(buf[pos + 2])
    else:
        return -1, 0
    if start + n > end:
        return -1, 0
    return start, n


@jit
def _sender_ok(buf, start, n):  # pragma: no cover - compiled
    """[A-Za-z0-9_.-]{1,200}, as shared.protocol.fields.SENDER_RE."""
    if n < 1 or n > 200:
        return False
    for i in range(n):
        c = buf[start + i]
        if not (48 <= c <= 57 or 65 <= c <= 90 or 97 <= c <= 122 or c == 95 or c == 46 or c == 45):
            return False
    return True


@jit
def _incarnation_ok(buf, start, n):  # pragma: no cover - compiled
    """[0-9a-f]{16}, as shared.protocol.messages._INCARNATION."""
    if n != 16:
        return False
    for i in range(n):
        c = buf[start + i]
        if not (48 <= c <= 57 or 97 <= c <= 102):
            return False
    return True


@jit
def _rows_finite(buf, start, count):  # pragma: no cover - compiled
    """The count float32 at buf[start:] (any alignment) are all finite: no exponent of all ones."""
    v = buf[start : start + 4 * count].view(np.uint32)
    for i in range(count):  # noqa: SIM110 (a compiled loop, not a generator)
        if (v[i] & 0x7F800000) == 0x7F800000:
            return False
    return True


@jit
def _rows_in_range(buf, start, rows, width, obs_dim):  # pragma: no cover - compiled
    """shared.protocol.fields.out_of_range finds nothing in the rows at buf[start:]: actions in [-1, 1],
    done 0 or 1, discount in [0, 1], obs, reward and next_obs within +-VALUE_MAX_ABS (a row is [obs,
    action, reward, next_obs, done, discount])."""
    v = buf[start : start + 4 * width * rows].view(np.float32)
    a1 = width - obs_dim - 3  # the action's end: obs_dim + act_dim
    for r in range(rows):
        row = r * width
        for c in range(width - 2):
            if v[row + c] < -VALUE_MAX_ABS or v[row + c] > VALUE_MAX_ABS:
                return False
        for c in range(obs_dim, a1):
            if v[row + c] < -1.0 or v[row + c] > 1.0:
                return False
        done, discount = v[row + width - 2], v[row + width - 1]
        if (done != 0.0 and done != 1.0) or discount < 0.0 or discount > 1.0:
            return False
    return True


@jit
def _parse_one(buf, pos, end, version, obs_dim, width, max_rows, t, out):  # pragma: no cover - compiled
    """Fill out (one row) for the payload buf[pos:end]; out[OK] stays 0 unless all of it is plain."""
    k_v, k_k, k_b, kind, k_sender, k_inc, k_seq, k_worker, k_pv, k_columns = t[:10]
    k_obs, k_dtype, k_shape, k_data, f32 = t[10:]
    if pos >= end or buf[pos] != _ENVELOPE_MAP:  # the envelope: {v, k, b}
        return
    p = _match(buf, pos + 1, end, k_v)
    v, p = _int(buf, p, end, 0)
    if p < 0 or v != version:
        return
    p = _match(buf, _match(buf, p, end, k_k), end, kind)
    p = _match(buf, p, end, k_b)
    if p < 0 or p >= end or buf[p] != _BODY_MAP:  # the body: a map of its fields
        return
    p = _match(buf, p + 1, end, k_sender)
    s0, sn = _str(buf, p, end)
    if s0 < 0 or not _sender_ok(buf, s0, sn):
        return
    p = _match(buf, s0 + sn, end, k_inc)
    i0, i_n = _str(buf, p, end)
    if i0 < 0 or not _incarnation_ok(buf, i0, i_n):
        return
    seq, p = _int(buf, _match(buf, i0 + i_n, end, k_seq), end, 0)
    _, p = _int(buf, _match(buf, p, end, k_worker), end, 0)
    _, p = _int(buf, _match(buf, p, end, k_pv), end, -1)
    p = _match(buf, p, end, k_columns)
    if p < 0 or p >= end or buf[p] != _COLUMNS_MAP:  # columns: {obs_dim, dtype, shape, data}
        return
    od, p = _int(buf, _match(buf, p + 1, end, k_obs), end, 0)
    if p < 0 or od != obs_dim:
        return
    p = _match(buf, _match(buf, p, end, k_dtype), end, f32)
    p = _match(buf, p, end, k_shape)
    if p < 0 or p >= end or buf[p] != _SHAPE_ARRAY:  # shape: [rows, width]
        return
    rows, p = _int(buf, p + 1, end, 1)
    w, p = _int(buf, p, end, 0)
    if p < 0 or rows > max_rows or w != width:
        return
    p = _match(buf, p, end, k_data)
    if p < 0 or p >= end:
        return
    b = buf[p]
    if b == 0xC4:
        d0, dn = p + 2, _uint(buf, p + 1, end, 1)
    elif b == 0xC5:
        d0, dn = p + 3, _uint(buf, p + 1, end, 2)
    elif b == 0xC6:
        d0, dn = p + 5, _uint(buf, p + 1, end, 4)
    else:
        return
    if dn != 4 * width * rows or d0 + dn != end:  # the rows' bytes, and nothing after them
        return
    if not _rows_finite(buf, d0, width * rows) or not _rows_in_range(buf, d0, rows, width, obs_dim):
        return
    out[OK], out[SEQ], out[ROWS], out[DATA] = PLAIN, seq, rows, d0
    out[SENDER], out[SENDER_LEN], out[INC], out[INC_LEN] = s0, sn, i0, i_n


@jit
def _parse(buf, starts, ends, version, obs_dim, width, max_rows, t, out):  # pragma: no cover - compiled
    for i in range(starts.size):
        _parse_one(buf, starts[i], ends[i], version, obs_dim, width, max_rows, t, out[i])


class FragmentParser:
    """Reads bursts of ExperienceFragment payloads for one run's spec (see the module's docstring)."""

    MAX_IDS = 4096  # (sender, incarnation) strings remembered; cleared beyond

    def __init__(self, spec: RunSpec, max_bytes: int):
        self.obs_dim = spec.obs_dim
        self.width = row_width(spec.obs_dim, spec.act_dim)
        self.max_rows = spec.max_fragment_rows
        self.max_bytes = max_bytes
        self._ids: dict[bytes, tuple[str, str]] = {}

    def parse(self, payloads: list[bytes]) -> tuple[np.ndarray, list[list[int]]]:
        """The burst joined into one uint8 buffer, and per payload [OK, SEQ, ROWS, DATA, SENDER, ...]
        (offsets into the buffer); OK is PLAIN only for a fragment this path could judge."""
        max_bytes = self.max_bytes
        if any(
            len(p) > max_bytes for p in payloads
        ):  # kept out of the buffer: decode_fragment names the limit
            payloads = [p if len(p) <= max_bytes else b"" for p in payloads]
        lens = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
        buf = np.frombuffer(b"".join(payloads), np.uint8)
        ends = np.cumsum(lens)
        out = np.zeros((len(payloads), _FIELDS), dtype=np.int64)
        _parse(buf, ends - lens, ends, WIRE_VERSION, self.obs_dim, self.width, self.max_rows, _TEMPLATE, out)
        return buf, out.tolist()

    def ids(self, buf: np.ndarray, row: list[int]) -> tuple[str, str]:
        """(sender, incarnation) of a PLAIN row (both already of their patterns)."""
        s0, i1 = row[SENDER], row[INC] + row[INC_LEN]
        key = buf[s0:i1].tobytes()  # the sender, the "incarnation" key and the incarnation
        got = self._ids.get(key)
        if got is None:
            if len(self._ids) >= self.MAX_IDS:
                self._ids.clear()
            sender = buf[s0 : s0 + row[SENDER_LEN]].tobytes().decode("ascii")
            inc = buf[row[INC] : i1].tobytes().decode("ascii")
            got = self._ids[key] = (sender, inc)
        return got


def warm_up_parser() -> None:
    """Compile (or load from numba's cache) the parser, so a shard's first burst is not slow."""
    from shared.protocol.transitions import empty_columns

    spec = RunSpec(1, 1, max_fragment_rows=2)
    payload = encode_fragment("w", "0" * 16, 1, 0, 0, empty_columns(1, 1, 2))
    FragmentParser(spec, len(payload)).parse([payload])
