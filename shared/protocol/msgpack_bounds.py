"""Bound the work of decoding msgpack before any of it is allocated.

msgpack is compact where Python is not: each empty map `{}` is one byte on the wire and about 72 bytes
of memory once unpacked, so a 64 MiB payload of them asks a receiver for 4.6 GiB. `count_items` walks
the encoded structure without building it (lengths are read, strings and binaries skipped), and refuses
a payload with more items, deeper nesting, ext types or a truncated tail before `msgpack.unpackb` builds
anything. Items are every value, container or scalar, map keys included: what unpacking would create.
The walk stops at the first item past the limit, so its own work is bounded by the limit too. It costs
about 0.4 us an item (25 us for a 256-row sample batch of 57 items, which msgpack unpacks in 8 us), and
decode_envelope walks only payloads of more bytes than their item limit.
"""

from __future__ import annotations

import struct

# Lead byte -> (how, a, b): SKIP a bytes; SIZED: a length field of a bytes, then the data (+ b bytes of
# ext type); CONTAINER: a fixed count a (b = 1 array, 2 map: items per entry) or, with a < 0, a
# length field of -a bytes; EXT and BAD are refused.
_SKIP, _SIZED, _CONTAINER, _EXT, _BAD = range(5)


def _table() -> list[tuple[int, int, int]]:
    t: list[tuple[int, int, int]] = [(_BAD, 0, 0)] * 256
    for b in range(0x00, 0x80):
        t[b] = (_SKIP, 0, 0)  # positive fixint
    for b in range(0xE0, 0x100):
        t[b] = (_SKIP, 0, 0)  # negative fixint
    for b in range(0x80, 0x90):
        t[b] = (_CONTAINER, b & 0x0F, 2)  # fixmap
    for b in range(0x90, 0xA0):
        t[b] = (_CONTAINER, b & 0x0F, 1)  # fixarray
    for b in range(0xA0, 0xC0):
        t[b] = (_SKIP, b & 0x1F, 0)  # fixstr
    t[0xC0] = t[0xC2] = t[0xC3] = (_SKIP, 0, 0)  # nil, false, true
    t[0xC4], t[0xC5], t[0xC6] = (_SIZED, 1, 0), (_SIZED, 2, 0), (_SIZED, 4, 0)  # bin 8/16/32
    t[0xD9], t[0xDA], t[0xDB] = (_SIZED, 1, 0), (_SIZED, 2, 0), (_SIZED, 4, 0)  # str 8/16/32
    t[0xCA], t[0xCB] = (_SKIP, 4, 0), (_SKIP, 8, 0)  # float 32/64
    t[0xCC], t[0xCD], t[0xCE], t[0xCF] = (_SKIP, 1, 0), (_SKIP, 2, 0), (_SKIP, 4, 0), (_SKIP, 8, 0)  # uint
    t[0xD0], t[0xD1], t[0xD2], t[0xD3] = (_SKIP, 1, 0), (_SKIP, 2, 0), (_SKIP, 4, 0), (_SKIP, 8, 0)  # int
    t[0xDC], t[0xDD] = (_CONTAINER, -2, 1), (_CONTAINER, -4, 1)  # array 16/32
    t[0xDE], t[0xDF] = (_CONTAINER, -2, 2), (_CONTAINER, -4, 2)  # map 16/32
    for b in (0xC7, 0xC8, 0xC9, 0xD4, 0xD5, 0xD6, 0xD7, 0xD8):
        t[b] = (_EXT, 0, 0)
    return t


_TABLE = _table()
_LEN = {1: struct.Struct(">B"), 2: struct.Struct(">H"), 4: struct.Struct(">I")}


class BoundsError(ValueError):
    """The payload's structure is past a limit: more items or deeper nesting than allowed."""


class NotMsgpack(ValueError):
    """The payload is not one well-formed msgpack object of the types der sends."""


def count_items(payload: bytes, max_items: int, max_depth: int) -> int:
    """The number of items `msgpack.unpackb(payload)` would create, walked without creating them.

    Raises BoundsError at the first item past `max_items` or nesting deeper than `max_depth`, and
    NotMsgpack at an ext type (der sends none), a byte msgpack never uses, a length running past the
    end, or bytes left over after the one top-level object."""
    n = len(payload)
    table, lens = _TABLE, _LEN
    pos = items = 0
    stack = [1]  # items still to read at each open level; the bottom level is the one top-level object
    while stack:
        if stack[-1] == 0:
            stack.pop()
            continue
        stack[-1] -= 1
        if pos >= n:
            raise NotMsgpack(f"truncated: an item expected at byte {pos} of {n}")
        lead = payload[pos]
        pos += 1
        items += 1
        if items > max_items:
            raise BoundsError(f"more than {max_items} msgpack items")
        how, a, b = table[lead]
        if how == _SKIP:
            pos += a
        elif how == _SIZED:
            if pos + a > n:
                raise NotMsgpack(f"truncated: a length field at byte {pos} of {n}")
            pos += a + lens[a].unpack_from(payload, pos)[0]
        elif how == _CONTAINER:
            if a >= 0:
                count = a
            else:
                if pos - a > n:
                    raise NotMsgpack(f"truncated: a length field at byte {pos} of {n}")
                count = lens[-a].unpack_from(payload, pos)[0]
                pos -= a
            if count:
                if len(stack) > max_depth:
                    raise BoundsError(f"nested deeper than {max_depth} levels")
                stack.append(count * b)
        elif how == _EXT:
            raise NotMsgpack(f"ext type 0x{lead:02x} at byte {pos - 1} (der's messages use none)")
        else:
            raise NotMsgpack(f"byte 0x{lead:02x} at {pos - 1} is not msgpack")
        if pos > n:
            raise NotMsgpack(f"truncated: item at byte {pos} runs past the end ({n} bytes)")
    if pos != n:
        raise NotMsgpack(f"{n - pos} bytes after the message's one object")
    return items
