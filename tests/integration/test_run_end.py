"""How a run ends where nothing stops it from outside (compose, several hosts). --until-done: a service
stops cleanly when the learner announces the run's end on the bus, after a malformed announcement keeps
serving, and a service without the flag never stops; `der status --expect`, compose.yaml's healthcheck,
on the same live services. stop.no_shard_s: a learner left with no live shard ends the run cleanly."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Callable

import pytest

from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.session import blocking_publisher
from shared.config import NO_SHARD_STOP
from shared.protocol.keys import Keys
from shared.protocol.messages import Done
from shared.spec import run_spec
from tests.support.cluster import alive, running, stats
from tests.support.processes import script
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration


def test_until_done_stops_on_the_learners_done_and_refuses_a_malformed_one(
    make_cfg: Callable, client
) -> None:
    cfg = make_cfg()
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    pool, shard, other = PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)
    pool.until_done = shard.until_done = True  # what service_main sets from --until-done
    with client(cfg) as session, running(session, cfg, [pool, shard, other]) as cluster:
        threads = {svc: th for svc, th, _, _ in cluster._running.values()}
        # compose.yaml's healthcheck: der status --expect answers on the live tokens.
        status = [script("der"), "status", "--run-id", cfg.run_id, "--hub", cfg.bus.hub, "--wait", "0.5"]
        live = subprocess.run(
            [*status, "--expect", "pool", "--expect", "replay/0"], capture_output=True, text=True, timeout=60
        )
        assert live.returncode == 0 and "live: pool, replay/0" in live.stdout, live.stdout + live.stderr
        gone = subprocess.run([*status, "--expect", "learner"], capture_output=True, text=True, timeout=60)
        assert gone.returncode == 1 and "not live: learner" in gone.stdout, gone.stdout + gone.stderr
        pub = blocking_publisher(session, keys.done)
        pub.put(b"\x93not a message")
        wait_for(
            lambda: stats(session, keys, "pool", "0").get("rejected.done") == 1, 10, what="a refused Done"
        )
        assert stats(session, keys, "replay", "0").get("rejected.done") == 1
        assert all(threads[s].is_alive() for s in (pool, shard, other))  # a bad message stops nothing

        pub.put(Done(reason="success_rate 0.9 >= 0.9", run_dir="runs/x").encode())
        wait_for(
            lambda: not threads[pool].is_alive() and not threads[shard].is_alive(),
            15,
            what="the --until-done services to stop",
        )
        assert pool.run_done == shard.run_done == "success_rate 0.9 >= 0.9"
        assert not alive(session, keys, "pool", "0") and not alive(session, keys, "replay", "0")
        # Without the flag a service keeps serving: `der run` stops its services itself.
        assert threads[other].is_alive() and alive(session, keys, "replay", "1") and other.run_done is None
        pub.undeclare()


def test_a_learner_with_no_live_shard_for_no_shard_s_ends_the_run_with_its_checkpoint(
    make_cfg: Callable, client
) -> None:
    cfg = make_cfg("stop.no_shard_s=3")
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    shard, learner = ReplayService(cfg, spec, 0), LearnerService(cfg, spec)
    with client(cfg) as session, running(session, cfg, [shard, learner]) as cluster:
        learner_thread = next(th for svc, th, _, _ in cluster._running.values() if svc is learner)
        wait_for(lambda: learner.shards.members() == ["0"], 15, what="the learner to see shard 0")
        cluster.stop(shard)
        # The shard's token goes with its session; then 3 s with none live, seen at a 2 s stats poll.
        wait_for(lambda: not learner_thread.is_alive(), 30, what="the learner to end the run")
        assert not alive(session, keys, "learner", "0")
    summary = json.loads((cfg.run_dir / "summary.json").read_text())
    assert summary["reason"].startswith(NO_SHARD_STOP) and "stop.no_shard_s=3" in summary["reason"]
    assert (cfg.run_dir / "checkpoints" / "final.pt").is_file()
