"""Two runs share one `der router` without mixing: each run's services are the router's clients, and
each learner hands out worker slots to its own actor only, counts its own workers, and each run's shards
store only their run's experience (every key is under der/<run_id>/)."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.protocol.keys import Keys
from shared.spec import run_spec
from tests.support.cluster import running, stats
from tests.support.processes import script, start, terminate
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.integration


def _cfg(make_cfg: Callable, endpoint: str):
    cfg = make_cfg("bus.hub=null", "bus.mode=client", "actor.workers=1", "actor.max_steps_per_s=100")
    cfg.bus.connect = [endpoint]
    return cfg


def _services(cfg) -> list:
    spec = run_spec(cfg)
    return [PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1),
            LearnerService(cfg, spec), ActorService(cfg, spec, "0", use_threads=True)]  # fmt: skip


def test_two_runs_share_a_router_and_never_see_each_other(make_cfg: Callable, client, tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    router = start([script("der"), "router", "--listen", endpoint], log)
    try:
        wait_for(lambda: "listening" in log.read_text(), 30, "the router to listen")
        a, b = _cfg(make_cfg, endpoint), _cfg(make_cfg, endpoint)
        ka, kb = Keys(a.run_id), Keys(b.run_id)
        with client(a) as session, running(session, a, _services(a)), running(session, b, _services(b)):
            for keys in (ka, kb):  # both train on their own: their worker's fragments are stored and acked
                wait_for(lambda k=keys: (stats(session, k, "worker", "0.w0").get("acked") or 0) > 5, 60,
                         what=f"run {keys.run_id}'s worker to be acked")  # fmt: skip
            for keys in (ka, kb):
                learner = stats(session, keys, "learner", "0")
                # Each learner saw one actor, its own: both handed out worker index 0, to actor 0.
                assert learner["worker_slots"] == {"actors": 1, "handed_out": 1, "regrown": 0}
                assert learner["workers"]["known"] == 1
                inserted = sum(
                    stats(session, keys, "replay", str(k))["shard"]["inserted"]["agent"] for k in (0, 1)
                )
                sent = stats(session, keys, "worker", "0.w0")
                assert 0 < inserted <= 50 * sent["sent"]  # its shards hold its worker's rows, no more
                assert stats(session, keys, "pool", "0").get("rejected", 0) == 0
            tokens = session.liveliness().get("der/*/alive/**", timeout=2)
            alive = {str(r.ok.key_expr).split("/")[1] for r in tokens if r.ok is not None}
            assert alive == {a.run_id, b.run_id}
    finally:
        code, _ = terminate(router)
    assert code == 0
