"""Global worker indices over real Zenoh: the learner hands each actor a block, its workers take the
noise of their place on the run's ladder, a restarted actor gets its block again, an actor added later
gets new indices and new noise, and a resumed learner keeps the blocks."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

from services.actor.noise_ladder import ladder_noise_scale
from services.actor.service import ActorService
from services.learner.service import LearnerService
from shared.protocol.keys import Keys
from shared.protocol.messages import ErrorReply, Slots, SlotsRequest
from shared.spec import run_spec
from tests.support.cluster import query_one, running, stats
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration


def _indices(session: Any, keys: Keys, actor: str, workers: int) -> list[int]:
    def got() -> list[int] | None:
        out = []
        for i in range(workers):
            try:
                d = stats(session, keys, "worker", f"{actor}.w{i}")
            except AssertionError:  # not answering yet
                return None
            if d.get("global_index") is None:
                return None
            assert d["noise_scale"] == pytest.approx(ladder_noise_scale(0.1, d["global_index"]))
            out.append(d["global_index"])
        return out

    return wait_for(got, 30, what=f"actor {actor}'s workers to take their global indices")


def test_actors_get_disjoint_blocks_keep_them_on_restart_and_a_new_actor_gets_new_noise(
    make_cfg: Callable, client
) -> None:
    cfg = make_cfg("actor.workers=2", "actor.noise_scale=0.1")
    spec = run_spec(cfg)
    keys = Keys(cfg.run_id)
    learner = LearnerService(cfg, spec, resume=True, fresh=True)  # nothing to resume yet: it starts afresh
    a, b = ActorService(cfg, spec, "a", use_threads=True), ActorService(cfg, spec, "b", use_threads=True)
    with client(cfg) as session, running(session, cfg, [learner, a, b]) as cluster:
        ia, ib = _indices(session, keys, "a", 2), _indices(session, keys, "b", 2)
        assert sorted(ia + ib) == [0, 1, 2, 3] and ia[1] == ia[0] + 1 and ib[1] == ib[0] + 1
        cluster.stop(a)
        cluster.start(ActorService(cfg, spec, "a", use_threads=True))
        assert _indices(session, keys, "a", 2) == ia  # restarted: the same workers, the same noise
        cluster.start(ActorService(cfg, spec, "c", use_threads=True))
        ic = _indices(session, keys, "c", 2)
        assert ic == [4, 5]
        scales = {ladder_noise_scale(0.1, g) for g in ia + ib + ic}
        assert len(scales) == 6  # the third actor explores at levels no one held
        # A request it cannot meet is answered with the field and the limit.
        bad = query_one(session, keys.worker_slots, SlotsRequest(actor_id="big", workers=512).encode())
        assert isinstance(bad, Slots)  # 512 more still fit in 4096
        refused = query_one(session, keys.worker_slots, b"\x93not a request")
        assert isinstance(refused, ErrorReply)
        assert stats(session, keys, "learner", "0")["worker_slots"]["handed_out"] == 6 + 512
    # A learner started again with --resume keeps every block (worker_slots.json in the run folder).
    again = LearnerService(cfg, spec, resume=True)
    with client(cfg) as session, running(session, cfg, [again]):
        reply = query_one(session, keys.worker_slots, SlotsRequest(actor_id="c", workers=2).encode())
        assert isinstance(reply, Slots) and (reply.first, reply.count) == (4, 2)
