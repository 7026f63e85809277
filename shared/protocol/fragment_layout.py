"""The bytes of an ExperienceFragment on the wire, defined once.

The workers' writer (`encode_fragment` in messages.py) and the shard's compiled reader
(services/replay/ingest.py) both build from what is here, so the layout cannot drift between them.
It is msgpack, with the keys in this order:

    {v: WIRE_VERSION, k: "experience",
     b: {sender, incarnation, seq, worker, policy_version,
         columns: {obs_dim, dtype: "float32", shape: [rows, width], data: <rows x width float32>}}}

Any other encoding of the same message (keys in another order, another float width) is still valid:
the reader leaves it to `decode_fragment`, which reads any msgpack.
"""

from __future__ import annotations

from shared.protocol.wire import mp_str

KIND = "experience"
ENVELOPE_KEYS = ("v", "k", "b")
BODY_KEYS = ("sender", "incarnation", "seq", "worker", "policy_version", "columns")
COLUMNS_KEYS = ("obs_dim", "dtype", "shape", "data")
DTYPE = "float32"
SHAPE_LEN = 2  # [rows, width]

# msgpack's one-byte headers of the maps and the array (fixmap 0x80 | n, fixarray 0x90 | n).
ENVELOPE_MAP = 0x80 | len(ENVELOPE_KEYS)
BODY_MAP = 0x80 | len(BODY_KEYS)
COLUMNS_MAP = 0x80 | len(COLUMNS_KEYS)
SHAPE_ARRAY = 0x90 | SHAPE_LEN

KEY = {name: mp_str(name) for name in (*ENVELOPE_KEYS, *BODY_KEYS, *COLUMNS_KEYS)}
KIND_BYTES = mp_str(KIND)
DTYPE_BYTES = mp_str(DTYPE)
