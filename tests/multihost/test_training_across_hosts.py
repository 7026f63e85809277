"""Issue 35: der trains point-insertion with its services on separate hosts (network namespaces on a
bridge: pool and learner on one, each shard on its own, the actor on another):
- as a peer mesh over plain TCP, and over mutual TLS with certificates that name the hosts (verify_names);
- as clients of a `der router`, and so again with 200 ms round trip added to every link (100 ms each way,
  a delaying proxy) and 1% of the packets reaching each host lost.
The learner ends on its stop rule, and every other service stops cleanly on SIGTERM."""

from __future__ import annotations

import json

import pytest

from tests.support.netns import Network
from tests.support.spread_run import SpreadRun
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

TARGET = 0.5
BUDGET_S = 300


# topology -> (SpreadRun options, extra settings). Through the router with latency and loss, the learner keeps
# 16 sample queries in flight instead of 2: one takes about 4 x 100 ms there (two links each way).
TOPOLOGIES = {
    "tcp": ({}, []),
    "tls": ({"tls": True}, []),
    "router": ({"router": True}, []),
    "router-200ms-1pct": (
        {"router": True, "delay_ms": 100.0, "loss": 0.01},
        ["learner.requests_in_flight=16"],
    ),
}


@pytest.mark.parametrize("topology", list(TOPOLOGIES))
def test_trains_to_target_across_hosts(net: Network, tmp_path, topology: str) -> None:
    options, extra = TOPOLOGIES[topology]
    run = SpreadRun(net, tmp_path, f"hosts-{topology}", [
        f"stop.success_rate={TARGET}", f"stop.time_s={BUDGET_S}", "learner.min_iter_time_s=5", *extra,
    ], **options)  # fmt: skip
    run.start_all()
    summary_path = run.run_dir / "summary.json"
    try:
        wait_for(lambda: summary_path.exists() or run.procs["learner"].poll() is not None,
                 BUDGET_S + 120, "the learner's summary")  # fmt: skip
        wait_for(lambda: run.procs["learner"].poll() is not None, 30, "the learner to exit")
        assert run.procs["learner"].returncode == 0, run.all_logs()
        for name in run.procs:
            assert name == "learner" or run.procs[name].poll() is None, f"{name} died\n{run.all_logs()}"
        if options.get("loss"):  # the faults were real: packets lost at every host, links through the proxy
            dropped = {h.name: h.dropped_incoming() for h in net.hosts.values()}
            assert all(n > 0 for n in dropped.values()), dropped
            assert run.logs["proxy"].read_text().count("connection from") >= 5, run.log_tail("proxy")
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
