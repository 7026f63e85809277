"""A full disk under a shard's and the pool's state directory, over real Zenoh (issue 36, class 3).

Each service's state directory is a 1 MiB tmpfs (root). Once it is full, the write-ahead log cannot take
what arrives: the service acknowledges none of it (it defers it; on main it stored it, marked it seen and
then acked the resend as a duplicate that was never logged), says why in its stats, and keeps serving
reads; once space returns, the senders' resends are stored, and the log holds every acknowledged
message, once (what a restore replays)."""

from __future__ import annotations

import contextlib
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.delivery import AckedSender
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    EpisodeRecord,
    ExperienceFragment,
    SampleBatch,
    SampleRequest,
    decode_message,
)
from shared.service.durable import state_dir
from shared.service.persist import iter_records, read_wal
from shared.spec import run_spec
from tests.support.cluster import (
    TEST_INCARNATION,
    client_session,
    make_episode,
    make_fragment,
    query_one,
    running,
    wait_stat,
)

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(os.geteuid() != 0, reason="mounts a tmpfs (root)"),
]

ROWS = 40  # per fragment
WORKER = "disk-test.w0"


@contextlib.contextmanager
def tmpfs(path: Path, size: str = "1m") -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def fill(directory: Path) -> Path:
    """A file that takes every byte left under `directory`."""
    filler = directory / "filler"
    with open(filler, "wb", buffering=0) as f, contextlib.suppress(OSError):
        while True:
            f.write(b"\0" * 4096)
    return filler


def _send(sender: AckedSender, key: str, payloads: list[tuple[int, bytes]]) -> None:
    for seq, payload in payloads:
        sender.send(seq, payload, key)


@pytest.mark.parametrize("role", ["replay", "pool"])
def test_a_full_disk_acks_nothing_unlogged_and_the_resends_are_stored_once_space_returns(
    make_cfg, role: str
) -> None:
    cfg = make_cfg("replay.num_shards=1", "persist.checkpoint_every_s=1000", "persist.wal_fsync_s=0.2")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    name = "replay-0" if role == "replay" else "pool-0"
    if role == "replay":
        key, count = keys.shard_insert(0), lambda d: d["shard"]["inserted"]["agent"]
        batch = lambda lo, hi: [(s, make_fragment(WORKER, s, rows=ROWS).encode()) for s in range(lo, hi)]  # noqa: E731
    else:
        key, count = keys.pool_episodes, lambda d: d["episodes"]
        batch = lambda lo, hi: [(s, make_episode(WORKER, s).encode()) for s in range(lo, hi)]  # noqa: E731
    unit = ROWS if role == "replay" else 1
    with tmpfs(state_dir(cfg, name)) as disk, client_session(cfg) as session:
        token = session.liveliness().declare_token(keys.alive("worker", WORKER))
        svc = ReplayService(cfg, spec, 0) if role == "replay" else PoolService(cfg, spec)
        sender = AckedSender(session, WORKER, keys, timeout_s=1.0, max_unacked=64, max_attempts=1000,
                             incarnation=TEST_INCARNATION)  # fmt: skip
        try:
            with running(session, cfg, [svc]) as cluster:
                if role == "pool":
                    wait_stat(session, keys, "pool", "0", lambda d: d["workers"]["known"] == 1)
                _send(sender, key, batch(1, 11))
                assert sender.flush(20.0)
                before = wait_stat(session, keys, role, "0", lambda d: count(d) == 10 * unit)
                filler = fill(disk)
                _send(sender, key, batch(11, 21))
                full = wait_stat(
                    session, keys, role, "0",
                    lambda d: d["persist"]["failing"] is not None and d.get("inserts_deferred_disk", 0) >= 10,
                    20.0,
                )  # fmt: skip
                assert "No space left" in full["persist"]["failing"]["reason"], full["persist"]
                assert not sender.flush(3.0)  # nothing it sent since is acked while the disk is full
                assert count(full) == count(before), (full, before)  # ... nor stored
                if role == "replay":  # reads go on
                    assert isinstance(query_one(session, keys.shard_sample(0), SampleRequest(batch_size=8)),
                                      SampleBatch)  # fmt: skip
                filler.unlink()
                assert sender.flush(30.0), sender.counts  # the resends are taken once space returns
                after = wait_stat(session, keys, role, "0", lambda d: count(d) == 20 * unit, 10.0)
                assert after["persist"]["failing"] is None and after["persist"]["wal_write_errors"] >= 1
                # The log holds every message that was acked, once (a restore replays it): on main, those
                # sent while the disk was full were acked as duplicates of rows never logged.
                assert _logged_seqs(disk) == list(range(1, 21))
                cluster.stop(svc)
        finally:
            sender.close()
            token.undeclare()
        assert sender.counts["acked"] == 20, sender.counts


def _logged_seqs(directory: Path) -> list[int]:
    """The seq of every message in the service's write-ahead log, in order, repeats included."""
    seqs = []
    for path in sorted(directory.glob("*.wal")):
        for _tag, payload in iter_records(read_wal(path).records):
            seqs.append(decode_message(payload, (ExperienceFragment, EpisodeRecord)).seq)
    return seqs
