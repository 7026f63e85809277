"""Durable state for the replay shards and the pool: checksummed checkpoints plus a write-ahead log.

What "nothing acknowledged is lost" means here (docs/architecture.md, "Durability"):
- A service appends every message it accepts to its write-ahead log (WAL) *before* it acknowledges
  it. The write goes to the OS straight away (no user-space buffer), so a `kill -9` of the service
  loses nothing it acknowledged; `fsync` runs every `persist.wal_fsync_s`, so a host crash (power
  loss) loses at most that window of acknowledged data.
- A checkpoint is the whole state at one moment, written atomically (temp file, fsync, rename, fsync
  of the directory) with a BLAKE2b checksum over every byte. Checkpoint N is taken together with the
  start of WAL segment N: segment N holds exactly what was accepted after checkpoint N.
- Restoring loads the newest checkpoint that verifies and replays every WAL segment from its
  generation on, in order. A corrupt or truncated checkpoint is refused with its reason and the
  previous good one is used (its WAL segments are still kept). A torn last WAL record (the process
  died mid-append, before the ack) is cut off and counted; a bad frame in mid-segment is skipped to the
  next whole one, so the records after it are kept.
- A failed write (a full disk, EIO) is cut back to the last whole frame before the error is raised, and
  the caller acknowledges nothing of it (shared/service/durable.py); a failed checkpoint removes its
  temporary file.

Pure file I/O on numpy arrays and msgpack metadata; no Zenoh.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import mmap
import os
import re
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

try:  # zlib-ng's CRC32: the same values as zlib's, ~10x as fast (0.15 against 1.6 us for a 7 KB fragment)
    from zlib_ng.zlib_ng import crc32
except ImportError:  # pragma: no cover - a platform without its wheel
    from zlib import crc32

MAGIC = b"DERCKPT\x01"
_HEAD = struct.Struct("<8sQ")  # magic, header length
_DIGEST = 32  # BLAKE2b-256 over everything before it
_WAL_FRAME = struct.Struct("<II")  # record length, CRC32 of the record


@functools.lru_cache(maxsize=16)
def _tag_crc(tag: bytes) -> int:
    """CRC32 of a record tag, the start of its record's CRC (a burst's records share a few tags)."""
    return crc32(tag)


MAX_WAL_RECORD = 1 << 30
_NAME = re.compile(r"^(?P<stem>[A-Za-z0-9_.\-]+)-(?P<gen>\d{6,})\.(?P<ext>ckpt|wal)$")

log = logging.getLogger("der.persist")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; `reason` says why (truncated, corrupt, incompatible)."""

    def __init__(self, path: Path | str, reason: str):
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


# ---- checkpoint files ------------------------------------------------------------------------------
def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_checkpoint(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> int:
    """Write `meta` (msgpack-able) and `arrays` to `path` atomically; returns the file's size in bytes.

    Layout: magic, header length, header (msgpack: meta, total size and an array table of name, dtype,
    shape, offset, length), the arrays' raw bytes, then a BLAKE2b-256 digest of everything before it.
    """
    path = Path(path)
    table, offset = [], 0
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    for name, a in arrays.items():
        table.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                      "nbytes": a.nbytes})  # fmt: skip
        offset += a.nbytes
    header_wo_total = {"meta": meta, "arrays": table, "total": 0}
    # The total size is in the header; its msgpack length depends on the value, so fix it by iterating.
    total = 0
    for _ in range(3):
        header = msgpack.packb({**header_wo_total, "total": total}, use_bin_type=True)
        new_total = _HEAD.size + len(header) + offset + _DIGEST
        if new_total == total:
            break
        total = new_total
    header = msgpack.packb({**header_wo_total, "total": total}, use_bin_type=True)
    tmp = path.with_name(path.name + ".tmp")
    h = hashlib.blake2b(digest_size=_DIGEST)
    try:
        with open(tmp, "wb") as f:
            for chunk in (_HEAD.pack(MAGIC, len(header)), header):
                f.write(chunk)
                h.update(chunk)
            for a in arrays.values():
                mv = memoryview(a).cast("B") if a.nbytes else b""
                f.write(mv)
                h.update(mv)
            f.write(h.digest())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk gets its space back (and a restart has nothing to clean)
        raise
    fsync_dir(path.parent)
    return total


def read_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(meta, arrays) of a checkpoint file; CheckpointError if it is truncated, corrupt or not one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror or e})") from None
    if len(data) < _HEAD.size + _DIGEST:
        raise CheckpointError(path, f"truncated: {len(data)} bytes, not even a header")
    magic, header_len = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise CheckpointError(path, f"not a der checkpoint (magic {magic!r}, expected {MAGIC!r})")
    if _HEAD.size + header_len + _DIGEST > len(data):
        raise CheckpointError(path, f"truncated: {len(data)} bytes, the header alone needs {header_len}")
    try:
        header = msgpack.unpackb(data[_HEAD.size : _HEAD.size + header_len], raw=False)
        total = int(header["total"])
        table = header["arrays"]
        meta = header["meta"]
    except Exception as e:  # garbage where the header should be
        raise CheckpointError(path, f"corrupt header ({type(e).__name__}: {e})") from None
    if len(data) < total:
        raise CheckpointError(path, f"truncated: {len(data)} of {total} bytes")
    if len(data) > total:
        raise CheckpointError(path, f"corrupt: {len(data) - total} bytes beyond the recorded end ({total})")
    body = memoryview(data)[: total - _DIGEST]
    if hashlib.blake2b(body, digest_size=_DIGEST).digest() != data[total - _DIGEST :]:
        raise CheckpointError(path, "corrupt: checksum mismatch (BLAKE2b-256)")
    start = _HEAD.size + header_len
    arrays = {}
    for entry in table:
        count = int(np.prod(entry["shape"], dtype=np.int64))
        a = np.frombuffer(
            data, dtype=np.dtype(entry["dtype"]), count=count, offset=start + int(entry["offset"])
        )
        arrays[entry["name"]] = a.reshape(entry["shape"]).copy()
    return meta, arrays


# ---- write-ahead log -------------------------------------------------------------------------------
_IOV_MAX = 1020  # below Linux's IOV_MAX (1024): parts per writev


class WalWriter:
    """Appends framed records (length, CRC32, bytes) to one segment with unbuffered writes.

    `sync_in_background` fsyncs in a thread of its own: an fsync of a second's records took 20-30 ms
    here (more on a slow disk), a stall of the service's loop when it ran there. A failed background
    fsync is raised by the next call of either sync method."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.bytes = os.fstat(self._fd).st_size
        self.records = 0
        self._dirty = False
        self._sync_lock = threading.Lock()  # held by an fsync: close() never closes the fd under one
        self._syncer: threading.Thread | None = None
        self._sync_error: OSError | None = None
        self._torn = False  # a failed write left bytes past self.bytes that are not yet cut
        fsync_dir(self.path.parent)  # the segment's name survives a crash

    def append(self, record: bytes) -> None:
        if len(record) > MAX_WAL_RECORD:
            raise ValueError(f"WAL record of {len(record)} bytes exceeds {MAX_WAL_RECORD}")
        frame = _WAL_FRAME.pack(len(record), crc32(record)) + record
        self._cut_torn()
        try:
            written = os.write(self._fd, frame)
            while written < len(frame):  # os.write may write less (signals, a full disk); finish the frame
                written += os.write(self._fd, frame[written:])
        except OSError:
            self._cut_torn(failed=True)
            raise
        self.bytes += len(frame)
        self.records += 1
        self._dirty = True

    def _cut_torn(self, failed: bool = False) -> None:
        """After a failed write (a full disk, EIO), cut what it left past the last whole frame, so the
        next record never follows a torn one; while that cut cannot be made, every append raises."""
        if not (failed or self._torn):
            return
        self._torn = True
        os.ftruncate(self._fd, self.bytes)  # raises while it cannot (the append that called it fails)
        self._torn = False

    def append_tagged(self, records: list[tuple[bytes, bytes]]) -> None:
        """Append (tag, payload) records as `tag + payload` frames in one writev: no copy of a payload
        (the CRC runs over tag then payload), one system call for a burst of messages."""
        parts: list[bytes] = []
        total = 0
        for tag, payload in records:
            n = len(tag) + len(payload)
            if n > MAX_WAL_RECORD:
                raise ValueError(f"WAL record of {n} bytes exceeds {MAX_WAL_RECORD}")
            parts += (_WAL_FRAME.pack(n, crc32(payload, _tag_crc(tag))), tag, payload)
            total += _WAL_FRAME.size + n
        self._cut_torn()
        try:
            for i in range(0, len(parts), _IOV_MAX):
                chunk = parts[i : i + _IOV_MAX]
                size = sum(len(p) for p in chunk)
                written = os.writev(self._fd, chunk)
                if written < size:  # a short write (a signal, a nearly full disk): finish this chunk plainly
                    rest = b"".join(chunk)[written:]
                    while rest:
                        rest = rest[os.write(self._fd, rest) :]
        except OSError:  # none of the burst counts as logged: cut what was written of it
            self._cut_torn(failed=True)
            raise
        self.bytes += total
        self.records += len(records)
        self._dirty = True

    def _raise_sync_error(self) -> None:
        err, self._sync_error = self._sync_error, None
        if err is not None:
            raise err

    def _fsync(self) -> None:
        with self._sync_lock:
            if self._dirty and self._fd >= 0:
                self._dirty = False  # first: a record appended during the fsync marks it dirty again
                os.fsync(self._fd)

    def sync(self) -> None:
        """fsync now, in this thread (after any background fsync under way)."""
        self._raise_sync_error()
        self._fsync()

    def sync_in_background(self) -> None:
        """Start an fsync in a thread of its own unless one is under way."""
        self._raise_sync_error()
        if not self._dirty or (self._syncer is not None and self._syncer.is_alive()):
            return
        self._syncer = threading.Thread(
            target=self._background_fsync, daemon=True, name=f"fsync-{self.path.name}"
        )
        self._syncer.start()

    def _background_fsync(self) -> None:
        try:
            self._fsync()
        except OSError as e:
            self._dirty = True  # what it held is not known to be on disk
            self._sync_error = e

    def close(self) -> None:
        if self._fd >= 0:
            if self._syncer is not None:
                self._syncer.join()
            try:
                self.sync()
            except OSError as e:  # closing anyway: what was written is in the file (the OS has it)
                log.error("%s: the last fsync failed (%s)", self.path, e.strerror or e)
            with self._sync_lock:
                os.close(self._fd)
                self._fd = -1


@dataclass
class WalScan:
    """What reading one segment found: its records, and the bytes of torn or corrupt frames skipped."""

    records: list[bytes] = field(default_factory=list)
    torn_bytes: int = 0
    reason: str = ""
    resynced: int = 0  # records found again after a bad stretch (the rest of the segment was kept)


RESYNC_CRC_BUDGET = 16  # CRC work of a resync, in multiples of the bytes left: bounded, never quadratic


def _next_frame(data: Any, start: int) -> int:
    """The offset of the next whole, CRC-checked frame after `start`, or len(data) when there is none (or
    the search spent its budget). A bad stretch in mid-segment (a torn write followed by whole ones, a
    damaged sector) so costs only itself: the records after it are kept."""
    size = len(data)
    budget = RESYNC_CRC_BUDGET * (size - start)
    for q in range(start + 1, size - _WAL_FRAME.size + 1):
        n, crc = _WAL_FRAME.unpack_from(data, q)
        end = q + _WAL_FRAME.size + n
        if n == 0 or end > size:
            continue
        budget -= n
        if budget < 0:
            break
        if crc32(data[q + _WAL_FRAME.size : end]) == crc:
            return q
    return size


def iter_wal(path: Path, scan: WalScan | None = None) -> Iterator[bytes]:
    """Every whole, CRC-checked record of a segment, in order, read through a memory map (a restore never
    holds a whole segment in its own memory). A torn or bad frame is skipped to the next whole one (the
    frames after it are kept) and noted in `scan`: its bytes in torn_bytes, the first reason in reason."""
    scan = scan if scan is not None else WalScan()
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as data:
            pos = 0
            while pos < size:
                why = ""
                if pos + _WAL_FRAME.size > size:
                    why = "torn frame header"
                else:
                    n, crc = _WAL_FRAME.unpack_from(data, pos)
                    end = pos + _WAL_FRAME.size + n
                    if n > MAX_WAL_RECORD or end > size:
                        why = f"torn record ({n} bytes announced)"
                    else:
                        rec = data[pos + _WAL_FRAME.size : end]
                        if crc32(rec) != crc:
                            why = "CRC mismatch"
                if why:
                    scan.reason = scan.reason or f"{why} at byte {pos}"
                    nxt = _next_frame(data, pos)
                    scan.torn_bytes += nxt - pos
                    scan.resynced += nxt < size
                    pos = nxt
                    continue
                pos = end
                yield rec


def read_wal(path: Path) -> WalScan:
    """Every whole, CRC-checked record of a segment as a list (see iter_wal)."""
    scan = WalScan()
    scan.records = list(iter_wal(path, scan))
    return scan


# ---- a service's state directory ---------------------------------------------------------------------
@dataclass
class Restored:
    """The outcome of `StateDir.restore`: the checkpoint loaded, what was refused, the WAL to replay."""

    generation: int  # of the checkpoint loaded; -1: none (the state starts fresh)
    meta: dict[str, Any] | None
    arrays: dict[str, np.ndarray] | None
    refused: list[tuple[str, str]]  # (file, reason) of checkpoints that failed verification
    segments: list[Path]  # WAL segments after the checkpoint, in order
    missing_wal: list[int]  # generations whose segment should exist but does not
    wal_records: int = 0  # counted while records() runs
    wal_torn_bytes: int = 0

    def records(self) -> Iterator[bytes]:
        """The WAL records after the checkpoint, segment by segment, streamed; torn tails cut, counted."""
        for p in self.segments:
            scan = WalScan()
            for rec in iter_wal(p, scan):
                self.wal_records += 1
                yield rec
            if scan.torn_bytes:
                self.wal_torn_bytes += scan.torn_bytes
                kept = f", records after it kept ({scan.resynced} stretch(es))" if scan.resynced else ""
                log.warning("%s: skipped %d bytes (%s)%s", p.name, scan.torn_bytes, scan.reason, kept)

    def summary(self) -> dict[str, Any]:
        return {
            "generation": self.generation,
            "refused": [f"{Path(f).name}: {r}" for f, r in self.refused],
            "wal_records": self.wal_records,
            "wal_torn_bytes": self.wal_torn_bytes,
            "wal_segments": [p.name for p in self.segments],
            "missing_wal": self.missing_wal,
        }


class StateLocked(RuntimeError):
    """Another live process holds this state directory's lock (its pid in the message)."""


def lock_state(directory: Path, stem: str) -> int:
    """An exclusive lock on `directory/<stem>.lock` (flock, released when the process ends however it
    ends), with this process's pid written in it; StateLocked naming the holder's pid when another
    process holds it. Two shards started on one state appended to one log segment and pruned each
    other's files (issue 36)."""
    import fcntl

    path = directory / f"{stem}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
        os.close(fd)
        why = f"{directory}: the state of {stem} is held by pid {holder} ({path}); one process a state "
        raise StateLocked(why + "directory: stop that one first, or use another run_id / out_dir") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


class StateDir:
    """Checkpoints `<stem>-<gen>.ckpt` and WAL segments `<stem>-<gen>.wal` of one service instance.

    `log(record)` before acknowledging; `checkpoint(meta, arrays)` snapshots (the caller passes copies)
    and writes in a background thread while new records go to the next segment; `restore()` on start.
    Keeps the newest `keep` checkpoints and every WAL segment from the oldest kept one on.
    """

    def __init__(self, directory: Path, stem: str, keep: int = 2, fsync_s: float = 1.0):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.dir = Path(directory)
        self.stem = stem
        self.keep = keep
        self.fsync_s = fsync_s
        self.dir.mkdir(parents=True, exist_ok=True)
        self._lock_fd: int | None = lock_state(self.dir, stem)
        # Held by us alone now: a checkpoint's temporary file is what a write that failed or was
        # killed left (write_checkpoint renames it into place only when whole).
        for tmp in self.dir.glob(f"{stem}-*.ckpt.tmp"):
            if tmp.is_file():
                log.warning("removing %s, left by a checkpoint that never finished", tmp)
                tmp.unlink(missing_ok=True)
        self.generation = -1  # of the WAL segment being written
        self._wal: WalWriter | None = None
        self._writer: threading.Thread | None = None
        self._last_sync = 0.0
        self.last_checkpoint: dict[str, Any] = {}
        self.checkpoints_written = 0
        self.checkpoint_errors = 0

    def path(self, gen: int, ext: str) -> Path:
        return self.dir / f"{self.stem}-{gen:06d}.{ext}"

    def files(self, ext: str) -> dict[int, Path]:
        out = {}
        for p in self.dir.iterdir():
            m = _NAME.match(p.name)
            if m and m["stem"] == self.stem and m["ext"] == ext:
                out[int(m["gen"])] = p
        return dict(sorted(out.items()))

    def has_state(self) -> bool:
        return bool(self.files("ckpt") or self.files("wal"))

    # ---- start ---------------------------------------------------------------------------------------
    def restore(self) -> Restored:
        """Load the newest good checkpoint and find the WAL after it (Restored.records() streams it); then
        open a fresh segment for writing."""
        refused: list[tuple[str, str]] = []
        gen, meta, arrays = -1, None, None
        for g, p in reversed(self.files("ckpt").items()):
            try:
                meta, arrays = read_checkpoint(p)
                gen = g
                break
            except CheckpointError as e:
                refused.append((str(p), e.reason))
                log.warning("refused checkpoint %s", e)
        wal_files = self.files("wal")
        used, missing = [], []
        first = max(gen, 0)
        for g in range(first, max(wal_files, default=first - 1) + 1):
            if g in wal_files:
                used.append(wal_files[g])
            else:
                missing.append(g)
        if gen < 0 and wal_files and min(wal_files) > 0:
            missing = sorted(set(missing) | set(range(0, min(wal_files))))
        # New writes go to a segment after everything found, so nothing on disk is appended to twice.
        self.generation = max([gen, *wal_files, *self.files("ckpt")], default=-1) + 1
        self._open_segment(self.generation)
        return Restored(gen, meta, arrays, refused, used, missing)

    def start_fresh(self) -> None:
        """Begin without restoring: the directory must hold no state of this stem (never overwrite)."""
        if self.has_state():
            raise FileExistsError(
                f"{self.dir} already holds state of {self.stem} (checkpoints or WAL); restore it "
                f"(--restore), or choose another out_dir / run_id"
            )
        self.generation = 0
        self._open_segment(0)

    def _open_segment(self, gen: int) -> None:
        if self._wal is not None:
            self._wal.close()
        self._wal = WalWriter(self.path(gen, "wal"))

    # ---- serving ---------------------------------------------------------------------------------------
    def log(self, record: bytes) -> None:
        """Append one accepted message; call before acknowledging it."""
        assert self._wal is not None, "restore() or start_fresh() first"
        self._wal.append(record)

    def log_tagged(self, records: list[tuple[bytes, bytes]]) -> None:
        """Append accepted messages as tagged records (the same frames as `log(tagged(tag, payload))`),
        in one write; call before acknowledging them."""
        assert self._wal is not None, "restore() or start_fresh() first"
        self._wal.append_tagged(records)

    @property
    def wal_bytes(self) -> int:
        return self._wal.bytes if self._wal is not None else 0

    def maybe_sync(self, now: float) -> bool:
        """fsync the WAL (in the background) when fsync_s has passed since the last one; True when it
        did. Raises the OSError of a background fsync that failed since (its records stay due)."""
        if self._wal is not None and now - self._last_sync >= self.fsync_s:
            self._last_sync = now
            self._wal.sync_in_background()
            return True
        return False

    @property
    def busy(self) -> bool:
        return self._writer is not None and self._writer.is_alive()

    def checkpoint(self, meta: dict[str, Any], arrays: dict[str, np.ndarray], wait: bool = False) -> Path:
        """Checkpoint the state as of now (`arrays` must be copies the caller no longer changes).

        The next WAL segment starts now; the file is written in a background thread (or before
        returning, with `wait`). Returns the path the checkpoint will have.
        """
        self.wait()
        gen = self.generation + 1
        self.generation = gen
        self._open_segment(gen)  # records from now on belong after this checkpoint
        path = self.path(gen, "ckpt")
        self._writer = threading.Thread(target=self._write, args=(path, gen, meta, arrays), daemon=True,
                                        name=f"checkpoint-{self.stem}")  # fmt: skip
        self._writer.start()
        if wait:
            self.wait()
        return path

    def _write(self, path: Path, gen: int, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        import time

        t0 = time.monotonic()
        try:
            size = write_checkpoint(path, meta, arrays)
        except Exception as e:  # a full disk must not kill the service; the WAL still holds everything
            self.checkpoint_errors += 1
            log.error("checkpoint %s failed: %s", path, e)
            return
        self.checkpoints_written += 1
        self.last_checkpoint = {"path": str(path), "generation": gen, "bytes": size,
                                "seconds": round(time.monotonic() - t0, 3)}  # fmt: skip
        self._prune()

    def _prune(self) -> None:
        ckpts = self.files("ckpt")
        kept = list(ckpts)[-self.keep :]
        for g, p in ckpts.items():
            if g not in kept:
                p.unlink(missing_ok=True)
        oldest = kept[0] if kept else 0
        for g, p in self.files("wal").items():
            if g < oldest:
                p.unlink(missing_ok=True)

    def wait(self) -> None:
        if self._writer is not None:
            self._writer.join()
            self._writer = None

    def close(self) -> None:
        self.wait()
        if self._wal is not None:
            self._wal.close()
            self._wal = None
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # the flock goes with its last descriptor
            self._lock_fd = None


def iter_records(records: list[bytes]) -> Iterator[tuple[bytes, bytes]]:
    """(type tag, payload) of WAL records written as tag byte + payload by `tagged`."""
    for r in records:
        yield r[:1], r[1:]


def tagged(tag: bytes, payload: bytes) -> bytes:
    if len(tag) != 1:
        raise ValueError("a WAL record tag is one byte")
    return tag + payload
