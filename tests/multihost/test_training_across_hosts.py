"""Issue 35: der trains point-insertion with its services on separate hosts (network namespaces on a
bridge: pool and learner on one, each shard on its own, the actor on another), over plain TCP and over
mutual TLS with certificates that name the hosts (verify_names on); the learner ends on its stop rule
and every other service stops cleanly on SIGTERM."""

from __future__ import annotations

import json

import pytest

from tests.support.netns import Network
from tests.support.spread_run import SpreadRun
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

TARGET = 0.5
BUDGET_S = 300


@pytest.mark.parametrize("tls", [False, True], ids=["tcp", "tls"])
def test_trains_to_target_across_hosts(net: Network, tmp_path, tls: bool) -> None:
    run = SpreadRun(net, tmp_path, f"hosts-{'tls' if tls else 'tcp'}", [
        f"stop.success_rate={TARGET}", f"stop.time_s={BUDGET_S}", "learner.min_iter_time_s=5",
    ], tls=tls)  # fmt: skip
    run.start_all()
    summary_path = run.run_dir / "summary.json"
    try:
        wait_for(lambda: summary_path.exists() or run.procs["learner"].poll() is not None,
                 BUDGET_S + 120, "the learner's summary")  # fmt: skip
        wait_for(lambda: run.procs["learner"].poll() is not None, 30, "the learner to exit")
        assert run.procs["learner"].returncode == 0, run.all_logs()
        for name in ("actor", "replay-0", "replay-1", "pool"):
            assert run.procs[name].poll() is None, f"{name} died\n{run.all_logs()}"
        codes = run.stop_all()
    finally:
        net.close()
    assert all(c == 0 for c in codes.values()), (codes, run.all_logs())
    summary = json.loads(summary_path.read_text())
    assert summary["reason"].startswith("success_rate"), summary["reason"]
    assert summary["final_success_rate"] >= TARGET, summary
    for k in ("0", "1"):
        assert summary["shards"][k]["agent_size"] > 0, f"shard {k} received nothing across the network"
    assert summary["counters"].get("rejected", 0) == 0, summary["counters"]
