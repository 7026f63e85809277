"""Membership of the run (issue 8, part 4): shared/bus/members.py (ids ever seen holding a token, and the
grace of one not yet seen), the pool's rule for episodes of a sender that is no worker, and the weights
messages' incarnation fields."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from services.pool import service as pool_service
from services.pool.service import MEMBER_GRACE_S, PoolService
from shared.bus.members import KnownMembers, Probation, plausible_instance
from shared.config import load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import NotModified, RunSpec, Weights, WeightsRequest, decode_message
from shared.protocol.wire import WireError
from shared.spec import run_spec
from tests.support.factories import episode_record

pytestmark = pytest.mark.unit
KEYS = Keys("r1")
INC = "0123456789abcdef"


def _key(role: str, instance: str) -> str:
    return f"{KEYS.base}/alive/{role}/{instance}"


# ---- KnownMembers ----------------------------------------------------------------------------------
def test_a_member_is_known_from_its_token_on_and_stays_known_after_it_leaves() -> None:
    m = KnownMembers(KEYS, "worker")
    assert "a.w0" not in m
    m.on_sample(_key("worker", "a.w0"), put=True)
    assert "a.w0" in m and m.live() == ["a.w0"]
    m.on_sample(_key("worker", "a.w0"), put=False)
    assert "a.w0" in m and m.live() == [] and len(m) == 1  # its last episodes still count
    m.on_sample(_key("worker", "a.w0"), put=True)  # back (a restarted worker)
    assert m.live() == ["a.w0"] and len(m) == 1


@pytest.mark.parametrize(
    "key",
    [
        _key("replay", "0"),  # another role
        _key("worker", "x" * 65),  # too long
        f"{KEYS.base}/alive/worker/a/b",  # three chunks
        "der/other-run/alive/worker/a.w0",  # another run
        _key("worker", "a w0"),  # key syntax
    ],
)
def test_keys_der_does_not_declare_never_make_a_member(key: str) -> None:
    m = KnownMembers(KEYS, "worker")
    m.on_sample(key, put=True)
    assert len(m) == 0 and m.rejected == 1


def test_accept_filters_instances() -> None:
    m = KnownMembers(KEYS, "worker", accept=lambda inst: inst.startswith("a."))
    m.on_sample(_key("worker", "a.w0"), put=True)
    m.on_sample(_key("worker", "b.w0"), put=True)
    assert "a.w0" in m and "b.w0" not in m and m.rejected == 1


def test_the_oldest_member_no_longer_live_makes_room_and_live_ones_are_never_evicted() -> None:
    m = KnownMembers(KEYS, "worker", max_members=3)
    for i in range(3):
        m.on_sample(_key("worker", f"a.w{i}"), put=True)
    m.on_sample(_key("worker", "a.w1"), put=False)
    m.on_sample(_key("worker", "a.w3"), put=True)  # evicts a.w1, the only one gone
    assert "a.w1" not in m and {"a.w0", "a.w2", "a.w3"} <= set(m.live()) and m.evicted == 1
    assert not m.add("a.w4")  # all three live: refused and counted
    assert "a.w4" not in m and m.overflow == 1 and len(m) == 3
    assert m.stats() == {"known": 3, "live": 3, "rejected": 0, "overflow": 1, "evicted": 1}


def test_members_fed_from_another_thread_are_seen() -> None:
    m = KnownMembers(KEYS, "worker")
    threads = [
        threading.Thread(
            target=lambda k=k: [m.on_sample(_key("worker", f"t{k}.w{i}"), True) for i in range(500)]
        )
        for k in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(m) == 2000 and all(f"t{k}.w{i}" in m for k in range(4) for i in range(500))


def test_plausible_instances() -> None:
    assert plausible_instance("a.w0") and plausible_instance("x" * 64)
    for bad in ("", "x" * 65, "a/w0", "a*", None, 3):
        assert not plausible_instance(bad)


# ---- Probation -------------------------------------------------------------------------------------
def test_probation_lasts_its_grace_from_the_first_ask() -> None:
    p = Probation(2.0)
    assert p.waiting("a", 10.0) and p.waiting("a", 11.9)
    assert p.left("a", 11.5) == pytest.approx(0.5) and p.left("a", 13.0) == 0.0
    assert not p.waiting("a", 12.0) and not p.waiting("a", 100.0)
    assert p.waiting("b", 100.0)  # its own grace
    p.forget("a")
    assert p.waiting("a", 200.0)


def test_probation_tracks_at_most_max_ids() -> None:
    p = Probation(1.0, max_ids=2)
    for i, name in enumerate("abc"):
        p.waiting(name, float(i))
    assert len(p) == 2
    assert p.waiting("a", 50.0)  # forgotten, so a new grace


# ---- the pool: only episodes of workers of the run -------------------------------------------------
class _Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def pool(tmp_path: Any, monkeypatch: pytest.MonkeyPatch) -> tuple[PoolService, list, _Clock]:
    cfg = load_config(None, ["run_id=r1", f"out_dir={tmp_path}", "persist.enabled=false"])
    svc = PoolService(cfg, run_spec(cfg))
    acks: list[tuple] = []
    svc.ack = lambda sender, inc, accepted, rejected, deferred=None, retry_after_ms=0: acks.append(  # type: ignore[method-assign]
        (sender, accepted, rejected, deferred or [], retry_after_ms)
    )
    clock = _Clock()
    monkeypatch.setattr(pool_service, "time", clock)
    return svc, acks, clock


def test_the_pool_stores_a_workers_episode(pool: tuple[PoolService, list, _Clock]) -> None:
    svc, acks, _ = pool
    svc.workers.on_sample(_key("worker", "a.w0"), put=True)
    svc.on_episode(episode_record(sender="a.w0", seq=1))
    assert acks == [("a.w0", [1], [], [], 0)] and svc.counters["episodes_received"] == 1


def test_the_pool_defers_an_unknown_senders_episode_during_its_grace_then_stores_it_once_known(
    pool: tuple[PoolService, list, _Clock],
) -> None:
    """The token and the first episode travel apart: a genuine worker's first episode is never lost."""
    svc, acks, clock = pool
    svc.on_episode(episode_record(sender="a.w0", seq=1))
    clock.now += MEMBER_GRACE_S / 2
    svc.on_episode(episode_record(sender="a.w0", seq=1))  # the resend
    assert [a[3] for a in acks] == [[1], [1]]
    # resent once the grace is over (so a deferral spends one attempt, not one per retry)
    assert acks[0][4] > MEMBER_GRACE_S * 1000 and acks[1][4] > MEMBER_GRACE_S * 500
    assert svc.counters["deferred.not_an_actor"] == 2 and svc.counters["episodes_received"] == 0
    svc.workers.on_sample(_key("worker", "a.w0"), put=True)  # its token arrives
    svc.on_episode(episode_record(sender="a.w0", seq=1))
    assert acks[-1] == ("a.w0", [1], [], [], 0) and svc.counters["episodes_received"] == 1
    assert svc.counters["rejected.not_an_actor"] == 0


def test_the_pool_rejects_an_unknown_senders_episode_after_its_grace_naming_the_field(
    pool: tuple[PoolService, list, _Clock],
) -> None:
    svc, acks, clock = pool
    svc.on_episode(episode_record(sender="rogue", seq=1))
    clock.now += MEMBER_GRACE_S
    for _ in range(2):  # and on every resend: never acked as stored
        svc.on_episode(episode_record(sender="rogue", seq=1))
    assert acks[0][3] == [1]
    for sender, accepted, rejected, deferred, _ in acks[1:]:
        assert sender == "rogue" and accepted == [] and deferred == []
        assert rejected[0][0] == 1 and rejected[0][1].startswith("episode.sender:"), rejected
    assert svc.counters["rejected.not_an_actor"] == 2 and svc.counters["rejected"] == 2
    assert len(svc.store) == 0
    # a new sender name gets its own grace (deferred, still never stored)
    svc.on_episode(episode_record(sender="rogue2", seq=1))
    assert acks[-1][3] == [1] and len(svc.store) == 0


def test_the_pool_refuses_a_non_member_whatever_its_source_says(
    pool: tuple[PoolService, list, _Clock],
) -> None:
    """Only workers send to the pool (human demos reach the shards from files): `source` is the sender's
    word, so it exempts nothing."""
    svc, acks, clock = pool
    svc.on_episode(episode_record(sender="rogue", seq=1, source="human"))
    clock.now += MEMBER_GRACE_S
    svc.on_episode(episode_record(sender="rogue", seq=1, source="human"))
    assert acks[-1][2] and svc.counters["rejected.not_an_actor"] == 1 and len(svc.store) == 0


# ---- the weights messages' incarnations ------------------------------------------------------------
SPEC = RunSpec(obs_dim=13, act_dim=6)


def _weights(**over: Any) -> bytes:
    fields: dict[str, Any] = dict(
        incarnation=INC, version=7, arrays={"l0.weight": np.zeros((4, 13), np.float32)}, obs_count=10,
        obs_mean=np.zeros(13), obs_m2=np.ones(13), obs_clip=5.0,
    )  # fmt: skip
    fields.update(over)
    return Weights.model_construct(**fields).encode()


@pytest.mark.parametrize("inc", ["", "0123456789ABCDEF", "0123456789abcde", "0123456789abcdef0", 7])
def test_weights_and_not_modified_need_a_learner_incarnation(inc: Any) -> None:
    assert decode_message(_weights(), (Weights,), SPEC).incarnation == INC
    with pytest.raises(WireError, match="weights.incarnation"):
        decode_message(_weights(incarnation=inc), (Weights,), SPEC)
    with pytest.raises(WireError, match="not_modified.incarnation"):
        decode_message(NotModified.model_construct(incarnation=inc, version=1).encode(), (NotModified,), SPEC)


def test_a_weights_request_names_the_incarnation_held_or_none() -> None:
    assert WeightsRequest().have_incarnation == ""
    assert decode_message(WeightsRequest(have_version=3, have_incarnation=INC).encode(), (WeightsRequest,))
    for bad in ("evil", "0123456789ABCDEF", "0123456789abcdef\n"):
        with pytest.raises(WireError, match="weights_request.have_incarnation"):
            decode_message(WeightsRequest.model_construct(have_version=1, have_incarnation=bad).encode(),
                           (WeightsRequest,))  # fmt: skip
