"""Issue 35: faults a real network has, on a run spread over network-namespace hosts.

- A partition of the actors' host (its link down: every packet lost) for several leases, then healed:
  the workers hold what has no ack while no shard is reachable, resend it after the heal (counted), and
  every fragment and episode they sent is stored, once; training goes on.
- SIGSTOP of one shard for longer than the lease: the learner keeps training on the other shard, and
  samples from both again after SIGCONT.
- kill -9 of the learner, then a restart with --resume: its weights versions continue above every one it
  published, and no worker ever takes an older version than it held.
"""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from collections import Counter

import pytest

from tests.support.netns import Network
from tests.support.processes import MECHANICS
from tests.support.spread_run import Client, SpreadRun
from tests.support.stored import newest_state, stored_counts
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

LEASE_MS = 2000
MECHANIC_SETS = [
    "stop.success_rate=null", "stop.time_s=600", "learner.min_iter_time_s=2", "learner.learning_starts=500",
    f"bus.lease_ms={LEASE_MS}", MECHANICS,
]  # fmt: skip


def _learner(client: Client) -> dict:
    # For up to about 30 s after a host is cut off, queries between the hosts still connected time out now
    # and then (Zenoh's peer mesh; docs/architecture.md): ask again for longer than that before failing.
    stats = client.stats("learner", "0", within_s=90.0)
    assert stats is not None, "the learner answered no stats query for 90 s"
    return stats


def _batches(client: Client, shard: str) -> int:
    """Batches the learner has sampled from a shard, by the shard's count."""
    return (client.stats("replay", shard) or {}).get("batches_sampled", 0)


def _wait_training(client: Client, run: SpreadRun) -> None:
    def _trains() -> bool:
        for name, p in run.procs.items():
            assert p.poll() is None, f"{name} exited ({p.returncode})\n{run.all_logs()}"
        return _learner(client).get("updates", 0) > 50

    wait_for(_trains, 180, "the learner to train")


def test_a_partitioned_actor_host_resends_after_the_heal_and_loses_nothing(net: Network, tmp_path) -> None:
    # 12 s cut off: past the 5 attempts x 2 s that a message gets while its receiver is there.
    partition_s = 12.0
    run = SpreadRun(net, tmp_path, "partition", MECHANIC_SETS)
    run.start_all()
    client = run.client()
    try:
        _wait_training(client, run)
        net.partition(run.actor_host)
        cut = time.monotonic()
        # Seen here with a 2 s lease: 1.7 to 22 s until no service of the run still answers for the actor.
        wait_for(lambda: not client.alive("actor", "0"), 60, "the actor to drop out of the run's view")
        print(f"the cut-off actor dropped out of view after {time.monotonic() - cut:.1f} s")
        steps_cut = _learner(client)["env_steps"]
        time.sleep(max(0.0, partition_s - (time.monotonic() - cut)))
        steps_during = _learner(client)["env_steps"] - steps_cut
        net.heal(run.actor_host)
        wait_for(lambda: client.alive("actor", "0"), 60, "the actor back in the run's view after the heal")
        healed = _learner(client)
        wait_for(lambda: _learner(client)["env_steps"] > healed["env_steps"] + 2000, 120,
                 "experience from the actor after the heal")  # fmt: skip
        wait_for(lambda: _learner(client)["updates"] > healed["updates"] + 100, 60, "training after the heal")
        codes = run.stop_all()
    finally:
        client.close()
        net.close()
    assert all(c == 0 for c in codes.values()), (codes, run.all_logs())
    assert steps_during == 0, f"the learner counted {steps_during} env steps from a cut-off actor"
    text = run.logs["actor"].read_text()
    stops = re.findall(r"worker (\d) stopped \(incarnation ([0-9a-f]{16})\): .*?(\{.*\})", text)
    assert len(stops) == 2, text[-3000:]
    total: Counter[str] = Counter()
    for _, _, found in stops:
        total.update(json.loads(found))
    assert total["dropped"] == 0 and total["duplicate_stores"] == 0, total
    assert total["acked"] == total["sent"], total
    assert total["resent"] > 0, f"nothing was resent after the partition: {total}"
    # Every message the workers had acked is stored, once: by the shards' and the pool's own records.
    stored: Counter[str] = Counter()
    for name in ("replay-0", "replay-1", "pool-0"):
        for (sender, incarnation), n in stored_counts(newest_state(run.run_dir, name)).items():
            stored[f"{sender}/{incarnation}"] += n
    for w, incarnation, found in stops:
        counts = json.loads(found)
        assert stored[f"0.w{w}/{incarnation}"] == counts["acked"], (w, stored, counts)


def test_a_stopped_shard_is_left_out_while_stopped_and_sampled_again_after(net: Network, tmp_path) -> None:
    run = SpreadRun(net, tmp_path, "sigstop", MECHANIC_SETS)
    run.start_all()
    client = run.client()
    shard1 = run.procs["replay-1"]
    try:
        _wait_training(client, run)
        os.kill(shard1.pid, signal.SIGSTOP)
        stopped_at = time.monotonic()
        wait_for(lambda: not client.alive("replay", "1"), 60, "the stopped shard to drop out of view")
        at = _learner(client)["updates"]
        time.sleep(4.0)
        trained = _learner(client)["updates"] - at
        out_for = time.monotonic() - stopped_at
        os.kill(shard1.pid, signal.SIGCONT)
        wait_for(lambda: client.alive("replay", "1"), 60, "shard 1 back in the run's view")
        sampled = _batches(client, "1")
        wait_for(lambda: _batches(client, "1") > sampled, 60, "the learner to sample shard 1 again")
        zero = _batches(client, "0")
        wait_for(lambda: _batches(client, "0") > zero, 30, "the learner to sample shard 0 too")
        codes = run.stop_all()
    finally:
        client.close()
        net.close()
    assert out_for > LEASE_MS / 1000
    assert trained > 20, f"the learner trained {trained} updates in 4 s while shard 1 was stopped"
    assert all(c == 0 for c in codes.values()), (codes, run.all_logs())


def test_a_killed_learner_resumes_above_its_versions_and_no_worker_takes_an_older_one(
    net: Network, tmp_path
) -> None:
    run = SpreadRun(net, tmp_path, "lkill", MECHANIC_SETS)
    run.start_all()
    client = run.client()
    held: dict[str, list[tuple[str, int]]] = {"0.w0": [], "0.w1": []}  # (incarnation, version) seen
    watching = threading.Event()

    def _watch() -> None:
        while not watching.is_set():
            for w, seen in held.items():
                s = client.stats("worker", w, within_s=3.0) or {}
                if s.get("weights_version", -1) >= 0:
                    seen.append((s["weights_incarnation"], s["weights_version"]))
            time.sleep(0.2)

    watcher = threading.Thread(target=_watch, daemon=True)
    try:
        _wait_training(client, run)
        first = _learner(client)
        latest = run.run_dir / "checkpoints" / "latest.pt"
        wait_for(latest.exists, 60, "the learner's checkpoint of an iteration")
        watcher.start()
        wait_for(lambda: all(seen for seen in held.values()), 30, "the workers' weights versions")
        os.kill(run.procs["learner"].pid, signal.SIGKILL)
        run.procs["learner"].wait()
        last_published = max(v for seen in held.values() for _, v in seen)
        run.start("learner", ["--resume"])
        resumed = wait_for(lambda: _learner(client).get("resumed") or None, 120, "the resumed learner")
        new = _learner(client)["weights_incarnation"]
        wait_for(lambda: all(seen and seen[-1][0] == new for seen in held.values()), 60,
                 "both workers following the resumed learner")  # fmt: skip
        watching.set()
        watcher.join(10)
        codes = run.stop_all()
    finally:
        watching.set()
        client.close()
        net.close()
    assert new != first["weights_incarnation"]
    assert resumed["weights_version_from"] > last_published, (resumed, last_published)
    for w, seen in held.items():
        versions = [v for _, v in seen]
        assert versions == sorted(versions), f"worker {w} took an older version: {seen}"
    assert all(c == 0 for c in codes.values()), (codes, run.all_logs())
