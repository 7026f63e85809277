"""Issue 35: actors that join a run spread over network-namespace hosts. An actor started mid-run on a
host of its own gets new global worker indices from the learner and explores at noise levels no worker
of the run held; its experience reaches the shards and the learner counts it. A shard that joins mid-run
is filled and sampled; one that leaves is left out while training goes on."""

from __future__ import annotations

import signal

import pytest

from services.actor.noise_ladder import ladder_noise_scale
from tests.support.netns import Network
from tests.support.processes import MECHANICS
from tests.support.spread_run import SpreadRun
from tests.support.waiting import wait_for

pytestmark = [pytest.mark.multihost, pytest.mark.slow]

SETS = [
    "stop.success_rate=null", "stop.time_s=600", "learner.min_iter_time_s=2", "learner.learning_starts=500",
    "bus.lease_ms=2000", "actor.workers=2", MECHANICS,
]  # fmt: skip


def _workers(client, actor: str) -> list[dict]:
    def got() -> list[dict] | None:
        out = [client.stats("worker", f"{actor}.w{i}", within_s=5.0) for i in range(2)]
        if any(d is None or d.get("global_index") is None or d.get("steps", 0) < 50 for d in out):
            return None
        return out

    return wait_for(got, 120, f"actor {actor}'s workers to take their indices and step")


def test_an_actor_added_mid_run_gets_new_worker_indices_and_noise(net: Network, tmp_path) -> None:
    run = SpreadRun(net, tmp_path, "elastic", SETS)
    client = None
    try:
        run.start_all()
        client = run.client()
        first = _workers(client, "0")
        assert sorted(d["global_index"] for d in first) == [0, 1]
        wait_for(lambda: (client.stats("learner", "0") or {}).get("updates", 0) > 20, 180, "training")
        steps_before = client.stats("learner", "0")["env_steps"]

        run.start_actor("late")
        late = _workers(client, "late")
        assert sorted(d["global_index"] for d in late) == [2, 3]
        base = run.cfg().actor.noise_scale
        for d in first + late:
            assert d["noise_scale"] == pytest.approx(ladder_noise_scale(base, d["global_index"]))
        assert len({round(d["noise_scale"], 12) for d in first + late}) == 4  # new levels, none repeated
        learner = client.stats("learner", "0")
        assert learner["worker_slots"] == {"actors": 2, "handed_out": 4, "regrown": 0}

        # Its experience is the run's: acknowledged by the shards, counted by the learner.
        def counted() -> bool:
            sent = [client.stats("worker", f"late.w{i}") or {} for i in range(2)]
            return (
                all(s.get("acked", 0) > 5 for s in sent)
                and client.stats("learner", "0")["env_steps"] > steps_before
            )

        wait_for(counted, 120, "the late actor's fragments acked and its env steps counted")
        for name, p in run.procs.items():
            assert p.poll() is None, f"{name} exited ({p.returncode})\n{run.all_logs()}"
    finally:
        if client is not None:
            client.close()
        run.stop_all()


def test_a_shard_that_joins_mid_run_is_filled_and_sampled_and_one_that_leaves_is_left_out(
    net: Network, tmp_path
) -> None:
    """Shard 1 starts on its own host after the learner trains on shard 0 alone: the workers send it
    fragments and the learner samples it. SIGTERM'd, it leaves cleanly (exit 0): training goes on with
    shard 0, whose acknowledged inserts keep growing."""
    run = SpreadRun(net, tmp_path, "shards", SETS)
    client = None
    try:
        run.start("pool")
        run.start("replay-0")
        run.start("learner")
        run.start("actor")
        client = run.client()
        wait_for(
            lambda: (client.stats("learner", "0") or {}).get("updates", 0) > 20, 180, "training on shard 0"
        )
        run.start("replay-1")

        def shard1_used() -> bool:
            s = client.stats("replay", "1", within_s=5.0) or {}
            return s.get("shard", {}).get("agent_size", 0) > 0 and s.get("batches_sampled", 0) > 0

        wait_for(shard1_used, 120, "shard 1 filled by the workers and sampled by the learner")
        run.procs["replay-1"].send_signal(signal.SIGTERM)
        code = run.procs["replay-1"].wait(timeout=30)
        assert code == 0, run.log_tail("replay-1")
        wait_for(lambda: not client.alive("replay", "1"), 30, "shard 1 out of the run's view")
        before = (client.stats("learner", "0"), client.stats("replay", "0"))

        def going_on() -> bool:
            learner, shard0 = client.stats("learner", "0"), client.stats("replay", "0")
            return (learner["updates"] > before[0]["updates"] + 20
                    and shard0["shard"]["inserted_total"] > before[1]["shard"]["inserted_total"])  # fmt: skip

        wait_for(going_on, 60, "training and inserts going on with shard 0 alone")
        for name, p in run.procs.items():
            assert name == "replay-1" or p.poll() is None, f"{name} exited ({p.returncode})\n{run.all_logs()}"
    finally:
        if client is not None:
            client.close()
        run.stop_all()
