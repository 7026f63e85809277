"""All four services in one process, each with its own Zenoh session on loopback, train point-insertion
with DER; the pool's episodes must reach every shard's demo zone (issue 2), with each learner algorithm
(issue 9: the pool, zone and refresh paths do not depend on it).

The actor service runs in this process too; its env workers are spawned processes as always (issue 2:
"N worker processes"), so the learner is not starved by the GIL of env threads.
"""

from __future__ import annotations

import csv
import json
import threading

import pytest

from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.config import load_config
from shared.spec import run_spec
from tests.support.waiting import free_port

pytestmark = [pytest.mark.integration, pytest.mark.slow]

BUDGET_S = 290.0


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac"])
def test_inprocess_training_reaches_success_with_der(tmp_path, algorithm):
    cfg = load_config(
        "configs/point-insertion.yaml",
        [
            f"learner.algorithm={algorithm}",
            # Refresh each second once the pool has an episode: a run that reached 0.5 within 20 s, one
            # pool episode in, ended before every shard had inserted another 1,000 transitions.
            "der.refresh_interval_s=1.0",
            f"bus.hub=tcp/127.0.0.1:{free_port()}",
            f"out_dir={tmp_path}",
            "run_id=inproc",
            "stop.success_rate=0.5",
            "learner.min_iter_time_s=5",
            f"stop.time_s={BUDGET_S}",
        ],
    )
    spec = run_spec(cfg)
    services = [
        PoolService(cfg, spec),
        *(ReplayService(cfg, spec, k) for k in range(cfg.replay.num_shards)),
        LearnerService(cfg, spec),
        ActorService(cfg, spec, "0"),
    ]
    stop = threading.Event()
    threads = [threading.Thread(target=s.run, args=(stop,), name=s.role) for s in services]
    learner_thread = threads[-2]
    for t in threads:
        t.start()
    try:
        learner_thread.join(timeout=BUDGET_S + 60)
        assert not learner_thread.is_alive(), "the learner did not stop within its time budget"
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
    assert not any(t.is_alive() for t in threads), "a service did not stop within 10 s"

    summary = json.loads((cfg.run_dir / "summary.json").read_text())
    rows = list(csv.DictReader((cfg.run_dir / "progress.csv").read_text().splitlines()))
    assert rows, "no iteration was closed"
    assert summary["best_success_rate"] >= 0.5, summary
    assert summary["reason"].startswith("success_rate"), summary["reason"]
    # DER: episodes from the pool reached every shard's demo zone.
    shards = [s for s in services if isinstance(s, ReplayService)]
    for shard in shards:
        assert shard.counters["refreshes"] > 0, f"shard {shard.shard_id} never refreshed from the pool"
        assert shard.shard.inserted["pool_demo"] > 0
    assert max(int(r["zone_pool_total"]) for r in rows) > 0
    # ... and were trained on: the shards handed pool demos out in samples, and at least every trained
    # sample (prefetched batches that were never sent count too).
    sampled = [s.shard.sampled_by_source() for s in shards]
    assert sum(c["pool_demo"] for c in sampled) > 0, sampled
    assert sum(sum(c.values()) for c in sampled) >= summary["samples_trained"]
    # replay.prefetch (on by default): some of the learner's queries were answered with a batch sampled
    # while the shard was idle, and the updates it queued were applied.
    assert sum(s.counters["batches_prefetched"] for s in shards) > 0
    assert all(s.counters["priorities_applied"] > 0 for s in shards)
    assert (cfg.run_dir / "checkpoints" / "final.pt").is_file()
    assert summary["algorithm"] == algorithm
    # TensorBoard: every iteration's success rate at its env steps, and the shards' pool inserts.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(cfg.run_dir / "tensorboard"))
    acc.Reload()
    events = acc.Scalars("progress/success_rate")
    assert [e.step for e in events] == [int(r["env_steps"]) for r in rows]
    assert [round(e.value, 4) for e in events] == [float(r["success_rate"]) for r in rows]
    assert acc.Scalars("shard0/inserted_pool_demo")[-1].value > 0
