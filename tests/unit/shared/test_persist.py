"""Checkpoint files and the write-ahead log: round trips, refusal of damaged files, restore order."""

from __future__ import annotations

import contextlib
import logging
import os
import resource
import signal
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from shared.config import load_config
from shared.service.durable import Durability
from shared.service.persist import (
    CheckpointError,
    StateDir,
    WalScan,
    WalWriter,
    iter_records,
    iter_wal,
    read_checkpoint,
    read_wal,
    tagged,
    write_checkpoint,
)

pytestmark = pytest.mark.unit


def _arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((50, 13)).astype(np.float32),
        "uid": np.arange(50, dtype=np.int64),
        "empty": np.zeros((0, 6), dtype=np.float32),
        "flags": np.array([1, 0, 1], dtype=np.uint8),
    }


def test_checkpoint_round_trip_keeps_meta_dtypes_shapes_and_values(tmp_path: Path) -> None:
    path = tmp_path / "a.ckpt"
    meta = {"format": 1, "name": "shard", "nested": {"xs": [1, 2, 3]}, "rng": "{}"}
    size = write_checkpoint(path, meta, _arrays())
    assert size == path.stat().st_size
    got_meta, got = read_checkpoint(path)
    assert got_meta == meta
    for k, v in _arrays().items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape and np.array_equal(got[k], v)
        assert got[k].flags.writeable
    assert not list(tmp_path.glob("*.tmp"))  # the temp file was renamed into place


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda b: b[: len(b) // 2], r"truncated: \d+ of \d+ bytes"),
        (lambda b: b[:10], "truncated: 10 bytes, not even a header"),
        (lambda b: b + b"x", "corrupt: 1 bytes beyond the recorded end"),
        (lambda b: b[:-40] + bytes([b[-40] ^ 0xFF]) + b[-39:], "corrupt: checksum mismatch"),
        (lambda b: b"NOTACKPT" + b[8:], "not a der checkpoint"),
        (lambda b: b[:16] + b"\xc1" * 20 + b[36:], "corrupt header"),
    ],
)
def test_damaged_checkpoints_are_refused_with_the_reason(tmp_path: Path, damage, match: str) -> None:
    path = tmp_path / "a.ckpt"
    write_checkpoint(path, {"format": 1}, _arrays())
    path.write_bytes(damage(path.read_bytes()))
    with pytest.raises(CheckpointError, match=match) as e:
        read_checkpoint(path)
    assert str(path) in str(e.value)


def test_wal_reads_every_whole_record_and_cuts_a_torn_tail(tmp_path: Path) -> None:
    path = tmp_path / "x.wal"
    w = WalWriter(path)
    records = [b"F" + bytes([i]) * (i * 7) for i in range(20)]
    for r in records:
        w.append(r)
    w.close()
    assert read_wal(path).records == records and read_wal(path).torn_bytes == 0
    full = path.read_bytes()
    path.write_bytes(full[:-5])  # the process died in the middle of the last append
    scan = read_wal(path)
    assert scan.records == records[:-1] and scan.torn_bytes == len(records[-1]) + 8 - 5
    bad = bytearray(full)
    bad[-3] ^= 0x01  # a flipped bit in the last record
    path.write_bytes(bytes(bad))
    scan = read_wal(path)
    assert scan.records == records[:-1] and scan.reason.startswith("CRC mismatch")


def test_a_burst_written_with_writev_is_the_same_bytes_as_one_append_each(tmp_path: Path) -> None:
    records = [(b"F", bytes([i]) * (i * 13)) for i in range(40)] + [(b"E", b"")]
    one = WalWriter(tmp_path / "one.wal")
    for tag, payload in records:
        one.append(tagged(tag, payload))
    one.close()
    burst = WalWriter(tmp_path / "burst.wal")
    burst.append_tagged(records[:25])
    burst.append_tagged(records[25:])
    assert burst.records == len(records) and burst.bytes == (tmp_path / "one.wal").stat().st_size
    burst.close()
    assert (tmp_path / "burst.wal").read_bytes() == (tmp_path / "one.wal").read_bytes()
    assert list(iter_records(read_wal(tmp_path / "burst.wal").records)) == records


def test_a_burst_larger_than_one_writev_is_written_whole(tmp_path: Path) -> None:
    records = [(b"F", i.to_bytes(4, "little")) for i in range(2000)]  # 6,000 parts: several writev calls
    w = WalWriter(tmp_path / "big.wal")
    w.append_tagged(records)
    w.close()
    assert list(iter_records(read_wal(tmp_path / "big.wal").records)) == records


def test_tagged_records_round_trip() -> None:
    assert list(iter_records([tagged(b"F", b"abc"), tagged(b"E", b"")])) == [(b"F", b"abc"), (b"E", b"")]
    with pytest.raises(ValueError):
        tagged(b"FE", b"")


def _fill(state: StateDir, start: int, n: int) -> list[bytes]:
    recs = [f"rec{i}".encode() for i in range(start, start + n)]
    for r in recs:
        state.log(r)
    return recs


def test_restore_is_checkpoint_plus_the_wal_after_it(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0", keep=2)
    s.start_fresh()
    _fill(s, 0, 5)
    s.checkpoint({"upto": 5}, _arrays(), wait=True)
    after = _fill(s, 5, 3)
    s.close()  # as after kill -9: nothing more is written
    r = StateDir(tmp_path, "replay-0").restore()
    assert r.generation == 1 and r.meta == {"upto": 5} and r.refused == []
    assert list(r.records()) == after and r.missing_wal == []


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous_and_its_wal(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "pool-0", keep=3)
    s.start_fresh()
    _fill(s, 0, 2)
    s.checkpoint({"upto": 2}, _arrays(1), wait=True)
    between = _fill(s, 2, 4)
    newest = s.checkpoint({"upto": 6}, _arrays(2), wait=True)
    after = _fill(s, 6, 2)
    s.close()
    newest.write_bytes(newest.read_bytes()[:-100])  # truncated
    r = StateDir(tmp_path, "pool-0").restore()
    assert r.generation == 1 and r.meta == {"upto": 2}
    assert [Path(f).name for f, _ in r.refused] == [newest.name] and "truncated" in r.refused[0][1]
    assert list(r.records()) == between + after  # nothing acknowledged after the good checkpoint is lost


def test_no_checkpoint_yet_replays_the_whole_wal_and_restarts_chain(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-1")
    s.start_fresh()
    first = _fill(s, 0, 3)
    s.close()
    s2 = StateDir(tmp_path, "replay-1")
    r = s2.restore()
    assert r.generation == -1 and r.meta is None and list(r.records()) == first
    second = _fill(s2, 3, 2)  # a second life writes a new segment, never appends to the old one
    s2.close()
    r = StateDir(tmp_path, "replay-1").restore()
    assert list(r.records()) == first + second and len(r.segments) == 2


def test_old_checkpoints_and_their_wal_are_pruned(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0", keep=2)
    s.start_fresh()
    for i in range(4):
        _fill(s, i * 10, 2)
        s.checkpoint({"i": i}, _arrays(i), wait=True)
    s.close()
    assert sorted(s.files("ckpt")) == [3, 4]
    assert sorted(s.files("wal")) == [3, 4]


def test_start_fresh_never_overwrites_state(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0")
    s.start_fresh()
    s.log(b"x")
    s.close()
    with pytest.raises(FileExistsError, match="--restore"):
        StateDir(tmp_path, "replay-0").start_fresh()
    StateDir(tmp_path, "replay-1").start_fresh()  # another service's state does not count


def test_a_failed_checkpoint_write_is_counted_and_the_wal_kept(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0")
    s.start_fresh()
    recs = _fill(s, 0, 3)
    # The temp file's name is taken by a directory: the write fails (as on a full or broken disk).
    target = s.path(s.generation + 1, "ckpt")
    target.with_name(target.name + ".tmp").mkdir()
    s.checkpoint({"x": 1}, _arrays(), wait=True)
    s.close()
    assert s.checkpoint_errors == 1 and s.checkpoints_written == 0
    assert list(StateDir(tmp_path, "replay-0").restore().records()) == recs


def test_the_wal_is_fsynced_in_the_background_when_due(tmp_path: Path, monkeypatch) -> None:
    synced: list[int] = []
    real = __import__("os").fsync
    monkeypatch.setattr("shared.service.persist.os.fsync", lambda fd: (synced.append(fd), real(fd)))
    d = StateDir(tmp_path, "replay-0", fsync_s=1.0)
    d.start_fresh()
    synced.clear()  # the directory's fsync at the segment's creation
    d.log(b"one")
    d.maybe_sync(now=0.5)  # not due yet
    assert d._wal._syncer is None
    d.maybe_sync(now=2.0)
    d._wal._syncer.join(5)
    assert synced == [d._wal._fd] and not d._wal._dirty
    d.maybe_sync(now=4.0)  # nothing new: no fsync
    d._wal._syncer.join(5)
    assert len(synced) == 1
    d.close()
    assert read_wal(d.path(0, "wal")).records == [b"one"]


def test_a_failed_background_fsync_is_raised_by_the_next_sync(tmp_path: Path, monkeypatch) -> None:
    def failing(fd: int) -> None:
        raise OSError(5, "Input/output error")

    w = WalWriter(tmp_path / "a.wal")
    w.append(b"x")
    monkeypatch.setattr("shared.service.persist.os.fsync", failing)
    w.sync_in_background()
    w._syncer.join(5)
    with pytest.raises(OSError, match="Input/output error"):
        w.sync_in_background()
    assert w._dirty  # what the failed fsync held is still to be synced
    monkeypatch.undo()
    w.close()


def test_a_second_process_on_the_same_state_is_refused_naming_the_holder(tmp_path: Path) -> None:
    import subprocess
    import sys

    from shared.service.persist import StateLocked

    s = StateDir(tmp_path, "replay-0")
    s.start_fresh()
    code = (
        "import sys; from pathlib import Path; from shared.service.persist import StateDir, StateLocked\n"
        "try:\n    StateDir(Path(sys.argv[1]), 'replay-0')\n"
        "except StateLocked as e:\n    print(e); sys.exit(3)\n"
    )
    other = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=60
    )
    assert other.returncode == 3, other.stderr
    assert f"held by pid {__import__('os').getpid()}" in other.stdout
    with pytest.raises(StateLocked):  # a second handle in this process is refused as well
        StateDir(tmp_path, "replay-0")
    StateDir(tmp_path, "pool-0").close()  # another stem in the same directory has its own lock
    s.close()
    StateDir(tmp_path, "replay-0").close()  # released by close


def test_a_checkpoints_leftover_temporary_file_is_removed_at_start(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0")
    s.start_fresh()
    s.close()
    left = tmp_path / "replay-0-000003.ckpt.tmp"
    left.write_bytes(b"half a checkpoint")
    other = tmp_path / "pool-0-000001.ckpt.tmp"  # another service's: not ours to remove
    other.write_bytes(b"x")
    StateDir(tmp_path, "replay-0").close()
    assert not left.exists() and other.exists()


# ---- failed writes (issue 36, class 3) -------------------------------------------------------------------
@contextlib.contextmanager
def file_size_limit(nbytes: int) -> Iterator[None]:
    """Files of this process cannot grow past `nbytes` meanwhile (RLIMIT_FSIZE, SIGXFSZ ignored): a write
    that crosses the limit is cut short and the next fails with EFBIG, as writes do on a full disk."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


def test_a_write_that_fails_part_way_leaves_no_torn_frame_and_later_records_are_read(tmp_path: Path) -> None:
    """A burst cut short by a full disk is cut back to the last whole frame before the error is raised;
    on main its torn bytes stayed, and the reader dropped every record written after them."""
    path = tmp_path / "x.wal"
    w = WalWriter(path)
    first = [b"F" + bytes([i]) * 50 for i in range(5)]
    w.append_tagged([(r[:1], r[1:]) for r in first])
    good = path.stat().st_size
    with file_size_limit(good + 20), pytest.raises(OSError):
        w.append_tagged([(b"F", bytes([9]) * 100)] * 3)  # 20 bytes go out, then EFBIG
    assert path.stat().st_size == good and w.bytes == good
    with file_size_limit(good + 20), pytest.raises(OSError):
        w.append(b"F" + bytes(200))
    assert path.stat().st_size == good
    later = [b"F" + bytes([i]) * 30 for i in range(10, 13)]
    for r in later:
        w.append(r)
    w.close()
    scan = read_wal(path)
    assert scan.records == first + later and scan.torn_bytes == 0


def test_a_bad_frame_in_mid_segment_is_skipped_and_the_records_after_it_kept(tmp_path: Path) -> None:
    path = tmp_path / "x.wal"
    w = WalWriter(path)
    records = [b"F" + bytes([i]) * (10 + i) for i in range(20)]
    offsets = []
    for r in records:
        offsets.append(w.bytes)
        w.append(r)
    w.close()
    bad = bytearray(path.read_bytes())
    bad[offsets[5] + 8 + 3] ^= 0xFF  # a damaged byte inside record 5
    bad[offsets[12] + 1] ^= 0x40  # and a length field of record 12 that runs past the end
    path.write_bytes(bytes(bad))
    scan = read_wal(path)
    assert scan.records == records[:5] + records[6:12] + records[13:]
    assert scan.torn_bytes == (8 + len(records[5])) + (8 + len(records[12])) and scan.resynced == 2
    assert scan.reason == f"CRC mismatch at byte {offsets[5]}"
    # what a restore logs and counts
    d = StateDir(tmp_path / "state", "replay-0")
    d.start_fresh()
    d.close()
    path.replace(d.path(0, "wal"))
    r = StateDir(tmp_path / "state", "replay-0").restore()
    assert list(r.records()) == scan.records and r.summary()["wal_torn_bytes"] == scan.torn_bytes


def test_a_resync_search_is_bounded_and_a_garbage_tail_is_cut(tmp_path: Path) -> None:
    path = tmp_path / "x.wal"
    w = WalWriter(path)
    w.append(b"Fkept")
    w.close()
    with open(path, "ab") as f:
        f.write(np.random.default_rng(0).integers(0, 256, 200_000, dtype=np.uint8).tobytes())
    scan = WalScan()
    assert list(iter_wal(path, scan)) == [b"Fkept"]
    assert scan.torn_bytes == 200_000 and scan.resynced == 0


def test_a_checkpoint_that_fails_on_a_full_disk_removes_its_temporary_file(tmp_path: Path) -> None:
    s = StateDir(tmp_path, "replay-0")
    s.start_fresh()
    with file_size_limit(4096):
        s.checkpoint({"x": 1}, {"big": np.zeros(100_000, np.float32)}, wait=True)
    assert s.checkpoint_errors == 1 and not list(tmp_path.glob("*.tmp"))
    s.close()


def test_durability_says_a_failed_write_and_fsync_and_recovers(tmp_path: Path, monkeypatch) -> None:
    """log_records answers False (nothing logged, the caller acks nothing) while the WAL cannot be
    written, the failure is in the stats until a write succeeds again, and a failed fsync is counted,
    never raised (it crashed the service on main)."""
    cfg = load_config(None, [f"out_dir={tmp_path}", "run_id=disk", "persist.wal_fsync_s=0.5"])
    d = Durability(cfg, "replay-0", lambda: ({}, {}), logging.getLogger("test"))
    d.start(restore=False)
    assert d.log_records(b"F", [b"one"]) is True
    size = d.dir.wal_bytes
    with file_size_limit(size + 4):
        assert d.log_records(b"F", [b"two" * 10, b"three"]) is False
    st = d.stats()
    assert st["wal_write_errors"] == 1 and "too large" in st["failing"]["reason"].lower(), st
    assert d.log_records(b"F", [b"four"]) is True and d.stats()["failing"] is None
    real = os.fsync

    def failing(fd: int) -> None:
        raise OSError(5, "Input/output error")

    monkeypatch.setattr("shared.service.persist.os.fsync", failing)
    d.tick(1.0)  # starts a background fsync, which fails
    d.dir._wal._syncer.join(5)
    d.tick(2.0)  # its error comes out here: counted, not raised
    assert d.stats()["wal_fsync_errors"] == 1 and d.stats()["failing"]["what"] == "fsync"
    monkeypatch.setattr("shared.service.persist.os.fsync", real)
    d.tick(3.0)
    d.dir._wal._syncer.join(5)
    d.tick(4.0)
    assert d.stats()["failing"] is None
    d.close()
    assert read_wal(d.dir.path(0, "wal")).records == [b"Fone", b"Ffour"]
