"""Each service as its own process, started from its own CLI, trains point-insertion with DER; every
service stops cleanly on SIGTERM within 5 s (issue 2)."""

from __future__ import annotations

import csv
import json

import pytest

from tests.system.conftest import REPO, free_port, script, start, terminate, wait_for

pytestmark = pytest.mark.system

BUDGET_S = 300


def test_per_service_clis_train_and_stop_on_sigterm(tmp_path):
    port = free_port()
    common = [
        str(REPO / "configs" / "point-insertion.yaml"),
        "--run-id", "clis",
        "--set", f"bus.hub=tcp/127.0.0.1:{port}",
        "--set", f"out_dir={tmp_path}",
        "--set", "stop.success_rate=0.5",
        "--set", f"stop.time_s={BUDGET_S}",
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
        wait_for(lambda: (run_dir / "summary.json").exists(), BUDGET_S + 90, "the learner's summary.json")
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
    assert summary["best_success_rate"] >= 0.5, summary
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    assert max(int(r["zone_pool_total"]) for r in rows) > 0, "no pool episode reached a demo zone"
    assert "stopped" in (tmp_path / "replay-0.log").read_text()
