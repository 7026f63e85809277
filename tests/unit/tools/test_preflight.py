"""The checks `der run` makes before it starts anything (der/run/preflight.py: shared/service/preflight.py
and each role's services/<role>/checks.py): each refusal names the config key and says what to do."""

from __future__ import annotations

import pytest

from der.run.preflight import check_run
from services.replay.zone import zone_plan
from shared.config import load_config
from shared.service.preflight import PreflightError
from tests.support.paths import REPO

pytestmark = pytest.mark.unit

CONFIGS = REPO / "configs"


def _refused(*overrides: str, config: str = "point-insertion", roles=("pool", "replay", "learner", "actor")):
    cfg = load_config(CONFIGS / f"{config}.yaml", list(overrides), warn=lambda _: None)
    with pytest.raises(PreflightError) as e:
        check_run(cfg, roles)
    return e.value


def test_the_shipped_configs_pass():
    for name in ("point-insertion", "gymnasium", "peg-in-hole-fast", "lap-joint-fast"):
        lines = check_run(load_config(CONFIGS / f"{name}.yaml"))
        assert lines[0].startswith("env ") and any(x.startswith("replay: 2 shard(s)") for x in lines), name


def test_refusals_name_the_key():
    assert _refused("env.id=NoSuchEnv-v0").key == "env.id"
    assert _refused("env.id=CartPole-v1").key == "env.id"  # a Discrete action space
    e = _refused("env.kwargs.gravity=3")
    assert e.key == "env.kwargs" and "does not take gravity" in e.reason and "success_reward" in e.reason
    assert _refused("learner.learning_starts=200001").key == "learner.learning_starts"
    assert _refused("replay.capacity_total=40000000000").key == "replay.capacity_total"
    cfg = load_config(CONFIGS / "point-insertion.yaml")
    with pytest.raises(PreflightError, match="shard id 5 is not in 0..1"):
        check_run(cfg, ("replay",), shard_ids=[5])


def test_demos_that_cannot_be_had_name_the_env_and_the_three_ways_in():
    e = _refused("env.id=MountainCarContinuous-v0")
    assert e.key == "demos.source" and "no scripted demonstrator" in e.reason
    for way in ("--policy MODULE:FUNCTION", "teleoperation", "der demo import", "demos.source=files"):
        assert way in e.reason
    # Only the replay role preloads demos: the others pass.
    cfg = load_config(
        CONFIGS / "point-insertion.yaml", ["env.id=MountainCarContinuous-v0"], warn=lambda _: None
    )
    assert check_run(cfg, ("learner", "actor", "pool"))
    assert _refused("demos.path=demos/peg-in-hole", config="lap-joint-fast").key == "demos.path"
    assert "not found" in _refused("demos.path=/no/such/dir", config="lap-joint-fast").reason


def test_demos_that_do_not_fit_a_shard_are_refused_before_it_starts():
    # DER off keeps every demo for good, in at most half of a shard: 6 paper-preset demos need far more.
    e = _refused("der.enabled=false", "replay.capacity_total=4000", "env.kwargs.preset=paper",
                 config="peg-in-hole-fast")  # fmt: skip
    assert e.key == "replay" and "more than half the shard (1000 of 2000)" in e.reason
    # DER on: the zone grows to hold every demo (13,249 transitions of peg-in-hole's paper preset) and
    # an episode more, and the agent ring is the same as with DER off (issue 10, fixes 1 and 4).
    lines = {
        der: check_run(load_config(CONFIGS / "peg-in-hole.yaml", [f"der.enabled={der}"]), ("replay",))
        for der in ("true", "false")
    }
    assert "shard 0: zone 17249 for 13249 demo transitions, agent ring 316084" in "\n".join(lines["true"])
    assert "shard 0: zone 13249 for 13249 demo transitions, agent ring 316084" in "\n".join(lines["false"])


def test_zone_plan_matches_the_shards_rules():
    # DER off: the zone is the demos; both arms reserve max(demo_capacity, demos + room) slots.
    plan = {"capacity": 100, "demo_capacity": 5, "episode_room": 4, "protect": False}
    assert zone_plan([3, 4], der_enabled=False, **plan) == (7, 11)
    assert zone_plan([3, 4], der_enabled=True, **plan) == (11, 11)
    assert zone_plan([], der_enabled=True, **plan) == (5, 5) and zone_plan([], der_enabled=False, **plan) == (
        0,
        5,
    )
    with pytest.raises(ValueError, match=r"needs 51 slots"):
        zone_plan([40, 7], der_enabled=True, **plan)
    with pytest.raises(ValueError, match="must keep room"):
        zone_plan([3, 3], capacity=100, demo_capacity=8, episode_room=0, der_enabled=True, protect=True)
