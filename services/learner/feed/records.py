"""Fixed-size records between the trainer and its feeder, one pipe per direction, for the per-batch hot path.

A pickled `Connection` message costs the trainer about 15 us (send, poll, recv) and every poll of an
empty one 6 us; on top, a send wakes the other side's reader thread, which costs the sender 20-30 us
of its own CPU on this VM. Here each message is one 8-byte record written with one `os.write` (a
write of at most PIPE_BUF bytes is atomic, so a reader always gets whole records) and read without
blocking: the reader polls the pipe in its loop, so a writer never has anyone to wake unless the
reader chose to wait on it (`fileno` for `select`). Both directions are bounded by the slots (a slot
is in at most one record at a time), far below a pipe's capacity.

Records, unsigned 64-bit little-endian:
- ready (feeder -> trainer): slot | rows << 16 | shard << 40, a filled slot to train on;
- returned (trainer -> feeder): slot | done << 16, the slot's |TD| written (done=1: send it as the
  shard's priorities) or not (done=0: free the slot without priorities).

The pipe ends travel to the spawned feeder as `multiprocessing` Connections (which pass their file
descriptor along); their own framing is never used.
"""

from __future__ import annotations

import os
import struct
from multiprocessing.connection import Connection

RECORD = 8
MAX_SLOTS = 1 << 16
MAX_ROWS = 1 << 24
MAX_SHARD = 1 << 16
_SLOT_MASK, _ROWS_MASK = MAX_SLOTS - 1, MAX_ROWS - 1


def pack_ready(slot: int, rows: int, shard: int) -> int:
    if not (0 <= slot < MAX_SLOTS and 0 <= rows < MAX_ROWS and 0 <= shard < MAX_SHARD):
        raise ValueError(f"ready record out of range: slot {slot}, rows {rows}, shard {shard}")
    return slot | rows << 16 | shard << 40


def unpack_ready(record: int) -> tuple[int, int, int]:
    """(slot, rows, shard)"""
    return record & _SLOT_MASK, (record >> 16) & _ROWS_MASK, record >> 40


def pack_returned(slot: int, done: bool) -> int:
    if not 0 <= slot < MAX_SLOTS:
        raise ValueError(f"returned record out of range: slot {slot}")
    return slot | int(bool(done)) << 16


def unpack_returned(record: int) -> tuple[int, bool]:
    """(slot, done)"""
    return record & _SLOT_MASK, bool(record >> 16)


class RecordWriter:
    """The writing end: `put` one record or several in one atomic write."""

    def __init__(self, conn: Connection):
        self.conn = conn  # kept: closing it closes the descriptor
        self.fd = conn.fileno()

    def put(self, *records: int) -> None:
        """Raises OSError (BrokenPipeError) when the reader is gone."""
        if len(records) * RECORD > 4096:  # PIPE_BUF (POSIX: at least 512; 4096 on Linux)
            raise ValueError(f"{len(records)} records in one write; at most {4096 // RECORD}")
        os.write(self.fd, struct.pack(f"<{len(records)}Q", *records))

    def close(self) -> None:
        self.conn.close()


class RecordReader:
    """The reading end, non-blocking: `take` returns what is there (possibly nothing), None at EOF."""

    MAX_TAKE = 512

    def __init__(self, conn: Connection):
        self.conn = conn
        self.fd = conn.fileno()
        os.set_blocking(self.fd, False)

    def fileno(self) -> int:
        return self.fd

    def take(self) -> list[int] | None:
        try:
            data = os.read(self.fd, self.MAX_TAKE * RECORD)
        except BlockingIOError:
            return []
        if not data:
            return None  # every writer closed its end
        if len(data) % RECORD:  # cannot happen with whole-record writes; refuse rather than misread
            raise OSError(f"a partial record on the pipe ({len(data)} bytes)")
        return list(struct.unpack(f"<{len(data) // RECORD}Q", data))

    def close(self) -> None:
        self.conn.close()
