"""Issue 7, durability, tried the way it fails in practice: kill -9 of a worker and of a shard mid-run.

- A worker killed and restarted by its actor comes back as a new incarnation: every fragment and
  episode it sends after the restart is stored (counts match), none is mistaken for a duplicate.
- A shard killed mid-training and restarted with --restore gets back everything it had acknowledged
  (its checkpoint plus the write-ahead log after it: counts, priority sum, zone, uids); the learner
  keeps training on the other shard meanwhile; and no retry is stored twice across shards.
"""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from shared.bus.session import payload_bytes
from shared.config import load_config
from shared.protocol.messages import (
    Ack,
    CheckpointInfo,
    CheckpointRequest,
    Stats,
    StatsRequest,
    decode_message,
)
from shared.service.persist import read_checkpoint
from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script, start, terminate
from tests.support.stored import newest_state, seqs, stored_counts
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system

CONFIG = str(REPO / "configs" / "point-insertion.yaml")


def _children(pid: int) -> list[int]:
    try:
        return sorted(int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
    except FileNotFoundError:
        return []


def test_a_killed_worker_restarts_as_a_new_incarnation_and_all_it_sends_is_stored(tmp_path: Path) -> None:
    port = free_port()
    run = start([
        script("der"), "run", CONFIG, "--out", str(tmp_path), "--set", "run_id=wkill",
        "--set", f"bus.hub=tcp/127.0.0.1:{port}", "--set", "stop.success_rate=null",
        "--set", "stop.time_s=30", "--set", "learner.min_iter_time_s=5",
        "--set", "learner.learning_starts=500", "--set", MECHANICS,
    ], tmp_path / "der.log")  # fmt: skip
    run_dir = tmp_path / "wkill"
    actor_log = run_dir / "logs" / "actor-0.log"
    try:
        wait_for(lambda: actor_log.exists() and actor_log.read_text().count("started (incarnation") >= 2, 90,
                 "both workers to start")  # fmt: skip
        time.sleep(8)  # mid-run: worker 0 has sent fragments and been acknowledged
        actor = next(
            int(p) for p in os.listdir("/proc") if p.isdigit() and _cmdline(int(p)).count("services.actor")
            and "wkill" in _cmdline(int(p))
        )  # fmt: skip
        worker0 = _worker_pid(actor, 0)
        os.kill(worker0, signal.SIGKILL)
        wait_for(lambda: actor_log.read_text().count("worker 0 started (incarnation") >= 2, 30,
                 "worker 0 restarted by its actor")  # fmt: skip
        assert run.wait(timeout=120) == 0, (tmp_path / "der.log").read_text()[-3000:]
    finally:
        terminate(run)
    text = actor_log.read_text()
    lives = re.findall(r"worker 0 started \(incarnation ([0-9a-f]{16})", text)
    assert len(lives) == 2, text[-3000:]
    killed, restarted = lives
    assert f"incarnation {killed}):" not in text  # the killed life never logged a stop
    m = re.search(rf"worker 0 stopped \(incarnation {restarted}\): .*?(\{{.*\}})", text)
    assert m, text[-3000:]
    counts = json.loads(m.group(1))
    assert counts["sent"] > 0 and counts["acked"] == counts["sent"], counts
    assert counts["dropped"] == counts["rejected"] == counts["duplicate_stores"] == 0, counts
    stored = {"killed": 0, "restarted": 0}
    for name in ("replay-0", "replay-1", "pool-0"):
        per = stored_counts(newest_state(run_dir, name))
        stored["killed"] += per.get(("0.w0", killed), 0)
        stored["restarted"] += per.get(("0.w0", restarted), 0)
    assert stored["killed"] > 0, "the worker was killed before it sent anything: the test proves nothing"
    # Every fragment and episode the restarted worker sent is stored, once: the counts match.
    assert stored["restarted"] == counts["acked"], (stored, counts)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _worker_pid(actor: int, index: int) -> int:
    """Worker processes are spawned in index order at start: sorted by start time, the first is worker 0
    (the actor's other child, multiprocessing's resource tracker, is not spawned by spawn_main)."""
    kids = [p for p in _children(actor) if "spawn_main" in _cmdline(p)]
    assert len(kids) >= 2, f"actor {actor} has worker processes {kids}"
    return sorted(kids, key=lambda p: int(Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[19]))[
        index
    ]


class Client:
    """A Zenoh session of the test: stats and checkpoint queries, and a record of every ack sent."""

    def __init__(self, cfg: Any):
        from shared.bus.session import open_session
        from shared.protocol.keys import Keys

        self.keys = Keys(cfg.run_id)
        self.session = open_session(cfg.bus)
        self.acks: list[Ack] = []
        self._lock = threading.Lock()
        self._sub = self.session.declare_subscriber(f"{self.keys.base}/ack/**", self._on_ack)

    def _on_ack(self, sample: Any) -> None:
        ack = decode_message(payload_bytes(sample), (Ack,))
        with self._lock:
            self.acks.append(ack)

    def acked_by(self, receiver: str) -> set[tuple[str, int]]:
        with self._lock:
            return {(a.incarnation, s) for a in self.acks if a.receiver == receiver for s in a.accepted}

    def query(self, key: str, msg: Any, expect: type) -> Any:
        for reply in self.session.get(key, payload=msg.encode(), timeout=10.0):
            if reply.ok is not None:
                return decode_message(payload_bytes(reply.ok), (expect,))
        return None

    def stats(self, role: str, instance: str) -> dict[str, Any] | None:
        got = self.query(self.keys.stats(role, instance), StatsRequest(), Stats)
        return None if got is None else got.data

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def test_a_killed_shard_restores_all_it_acknowledged_while_training_goes_on(tmp_path: Path) -> None:
    port = free_port()
    sets = [
        f"bus.hub=tcp/127.0.0.1:{port}", f"out_dir={tmp_path}", "stop.success_rate=null", "stop.time_s=600",
        "learner.min_iter_time_s=2", "learner.learning_starts=500", "persist.checkpoint_every_s=null",
        "replay.capacity_total=400000", "actor.ack_timeout_s=0.5", "actor.max_attempts=50",
        "der.refresh_interval=1000000000", "bus.lease_ms=1000",
    ]  # fmt: skip
    common = [CONFIG, "--run-id", "skill", *[x for s in sets for x in ("--set", s)]]
    cfg = load_config(CONFIG, [*sets, "run_id=skill"])
    client = Client(cfg)  # first: it holds the hub, so no service's exit takes the hub away
    log = {n: tmp_path / f"{n}.log" for n in ("pool", "replay-0", "replay-1", "learner", "actor")}
    procs = {
        "pool": start([script("der-pool"), *common], log["pool"]),
        "replay-0": start([script("der-replay"), *common, "--shard-id", "0"], log["replay-0"]),
        "replay-1": start([script("der-replay"), *common, "--shard-id", "1"], log["replay-1"]),
        "learner": start([script("der-learner"), *common], log["learner"]),
        "actor": start([script("der-actor"), *common, "--workers", "2"], log["actor"]),
    }
    run_dir = tmp_path / "skill"
    try:
        wait_for(lambda: (client.stats("learner", "0") or {}).get("updates", 0) > 50, 120, "training")
        wait_for(lambda: len(client.acked_by("replay/1")) >= 20, 60, "20 fragments stored by shard 1")
        info = client.query(client.keys.checkpoint("replay", "1"), CheckpointRequest(), CheckpointInfo)
        assert info is not None and not Path(info.path).is_absolute() and (run_dir / info.path).is_file()
        time.sleep(3)  # acknowledged inserts after the checkpoint: only the write-ahead log holds them
        os.kill(procs["replay-1"].pid, signal.SIGKILL)
        procs["replay-1"].wait()
        acked_before = client.acked_by("replay/1")
        updates_at_kill = client.stats("learner", "0")["updates"]
        time.sleep(4)
        updates_while_dead = client.stats("learner", "0")["updates"] - updates_at_kill
        assert updates_while_dead > 20, "the learner stopped training while one shard was down"

        procs["replay-1"] = start([script("der-replay"), *common, "--shard-id", "1", "--restore"],
                                  tmp_path / "replay-1-restored.log")  # fmt: skip
        restored = None

        def _restored() -> bool:
            nonlocal restored
            restored = (client.stats("replay", "1") or {}).get("persist", {}).get("restored")
            return restored is not None

        wait_for(_restored, 60, "shard 1 back from its checkpoint")
        assert restored["generation"] == info.generation and restored["refused"] == [], restored
        assert restored["wal_fragments"] > 0, restored  # the 3 s after the checkpoint came back too

        # Exactly what the checkpoint holds plus the WAL after it: counts, priority sum, zone, uids.
        ckpt, arrays = read_checkpoint(run_dir / info.path)
        c = ckpt["shard"]
        rows = restored["wal_fragment_rows"]
        assert restored["inserted_agent"] == c["inserted"]["agent"] + rows, (c, restored)
        assert restored["size"] == len(arrays["shard.slots"]) + rows  # capacity not reached: no eviction
        assert restored["wal_episodes"] == 0  # no zone refresh in this test, so the zone is the checkpoint's
        zone = np.bincount(arrays["shard.source"][arrays["shard.slots"] < c["zone_capacity"]], minlength=3)
        assert restored["zone_by_source"] == {"agent": int(zone[0]), "human_demo": int(zone[1]),
                                              "pool_demo": int(zone[2])}  # fmt: skip
        leaf = c["max_priority"] ** c["alpha"]  # every row the WAL added got the max priority
        assert restored["priority_sum"] == pytest.approx(float(arrays["shard.priority"].sum()) + rows * leaf)
        # Nothing it acknowledged is lost, counted exactly: every acked (incarnation, seq) is stored again.
        after = client.query(client.keys.checkpoint("replay", "1"), CheckpointRequest(), CheckpointInfo)
        again, again_arrays = read_checkpoint(run_dir / after.path)
        lost = acked_before - {(i, q) for _, i, q in seqs(again)}
        assert lost == set(), f"{len(lost)} of {len(acked_before)} acknowledged fragments lost"
        # uids continue: every checkpointed row is still there under its uid, new rows got new ones.
        assert np.isin(arrays["shard.uid"], again_arrays["shard.uid"]).all()
        assert again["shard"]["next_uid"] >= c["next_uid"] + rows
        wait_for(lambda: client.stats("replay", "1")["shard"]["size"] > restored["size"], 30,
                 "inserts to the restored shard")  # fmt: skip
    finally:
        client.close()
        for name in ("learner", "actor", "replay-0", "replay-1", "pool"):
            terminate(procs[name])
    for name in ("learner", "actor", "replay-0", "replay-1", "pool"):
        assert procs[name].returncode == 0, f"{name}: {procs[name].returncode}"
    # Retries while shard 1 was down went to shard 0; none is stored by both.
    both = seqs(newest_state(run_dir, "replay-0")) & seqs(newest_state(run_dir, "replay-1"))
    assert both == set(), f"{len(both)} fragments stored by both shards"
    actor_text = log["actor"].read_text()
    stops = re.findall(r"stopped \(incarnation [0-9a-f]+\): .*?(\{.*\})", actor_text)
    assert len(stops) == 2, actor_text[-3000:]  # both workers stopped cleanly and reported their counts
    for found in stops:
        counts = json.loads(found)
        assert counts["duplicate_stores"] == 0 and counts["dropped"] == 0, counts
    # (Whether any resend had to move depends on a fragment being in flight at the kill; stored-twice
    # would show above either way.)


def test_a_second_shard_on_the_same_state_exits_2_naming_the_first_and_the_first_serves_on(
    tmp_path: Path,
) -> None:
    sets = [f"bus.hub=tcp/127.0.0.1:{free_port()}", f"out_dir={tmp_path}"]
    common = [CONFIG, "--run-id", "twice", *[x for s in sets for x in ("--set", s)], "--shard-id", "0"]
    first = start([script("der-replay"), *common], tmp_path / "first.log")
    try:
        wait_for(lambda: "started (run twice)" in (tmp_path / "first.log").read_text(), 90, "the first shard")
        second = start([script("der-replay"), *common, "--restore"], tmp_path / "second.log")
        assert second.wait(timeout=90) == 2
        text = (tmp_path / "second.log").read_text()
        assert f"held by pid {first.pid}" in text, text[-2000:]
        assert first.poll() is None  # the first never noticed
    finally:
        code, _ = terminate(first, within_s=30)
    assert code == 0
