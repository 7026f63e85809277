"""Each service as its own process, started from its own CLI, runs the point-insertion training with DER
(the learner trains, publishes weights, checkpoints); every service stops cleanly on SIGTERM within 5 s
(issue 2). The success-rate threshold is asserted by the in-process training test: a second learning
run in CI doubled the chance of a red build from learning variance alone (see docs/experiments.md)."""

from __future__ import annotations

import csv
import json

import pytest

from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script, start, terminate
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system

ITERATIONS = 4


def test_per_service_clis_train_and_stop_on_sigterm(tmp_path):
    port = free_port()
    common = [
        str(REPO / "configs" / "point-insertion.yaml"),
        "--run-id", "clis",
        "--set", f"bus.hub=tcp/127.0.0.1:{port}",
        "--set", f"out_dir={tmp_path}",
        "--set", "stop.success_rate=null",
        "--set", f"stop.iterations={ITERATIONS}",
        "--set", "learner.min_iter_time_s=3",
        "--set", "learner.learning_starts=1000",
        "--set", MECHANICS,
    ]  # fmt: skip
    procs = {
        "pool": start([script("der-pool"), *common], tmp_path / "pool.log"),
        "replay-0": start([script("der-replay"), *common, "--shard-id", "0"], tmp_path / "replay-0.log"),
        "replay-1": start([script("der-replay"), *common, "--shard-id", "1"], tmp_path / "replay-1.log"),
        "learner": start([script("der-learner"), *common], tmp_path / "learner.log"),
        "actor": start([script("der-actor"), *common, "--workers", "2"], tmp_path / "actor.log"),
    }
    run_dir = tmp_path / "clis"
    try:
        wait_for(
            lambda: (run_dir / "summary.json").exists(), ITERATIONS * 3 + 120, "the learner's summary.json"
        )
        wait_for(lambda: procs["learner"].poll() is not None, 15, "the learner to exit after its stop rule")
        assert procs["learner"].returncode == 0, (tmp_path / "learner.log").read_text()[-3000:]
        for name in ("actor", "replay-0", "replay-1", "pool"):
            assert procs[name].poll() is None, (
                f"{name} died: {(tmp_path / f'{name}.log').read_text()[-3000:]}"
            )
            code, took = terminate(procs[name])
            assert code == 0, f"{name} exit code {code}: {(tmp_path / f'{name}.log').read_text()[-3000:]}"
            assert took < 5.0, f"{name} took {took:.1f} s to stop on SIGTERM"
    finally:
        for p in procs.values():
            terminate(p)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["reason"] == f"reached {ITERATIONS} iterations", summary
    assert summary["learner_updates"] > 0 and summary["env_steps"] > 1000, summary
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    assert [int(r["iteration"]) for r in rows] == list(range(1, ITERATIONS + 1))
    assert int(rows[-1]["weights_version"]) > 1, "the learner never published new weights"
    for k in (0, 1):
        shard = summary["shards"][str(k)]
        assert shard["agent_size"] > 0, f"shard {k} received no experience"
        assert shard["zone_by_source"]["human_demo"] + shard["zone_by_source"]["pool_demo"] > 0
    assert summary["counters"].get("rejected", 0) == 0
    assert (run_dir / "checkpoints" / "final.pt").is_file()
    assert "stopped" in (tmp_path / "replay-0.log").read_text()
