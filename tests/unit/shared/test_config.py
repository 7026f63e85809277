"""Config rules that span sections, and --set env.id=OTHER with a file whose env.kwargs are not OTHER's."""

from __future__ import annotations

import pytest

from shared.config import ConfigError, load_config
from shared.envs import accepted_kwargs, split_kwargs
from tests.support.paths import REPO

pytestmark = pytest.mark.unit

CONFIGS = REPO / "configs"


def test_env_id_override_drops_the_files_kwargs_the_new_env_does_not_take():
    warnings: list[str] = []
    cfg = load_config(CONFIGS / "point-insertion.yaml", ["env.id=Pendulum-v1"], warn=warnings.append)
    assert cfg.env.id == "Pendulum-v1" and cfg.env.kwargs == {}
    assert len(warnings) == 1 and "success_reward" in warnings[0] and "Pendulum-v1" in warnings[0]
    # Kwargs the new env takes are kept; explicit kwargs overrides are the user's and are never touched.
    kept = load_config(CONFIGS / "point-insertion.yaml", ["env.id=Pendulum-v1", "env.kwargs.g=9.81"],
                       warn=warnings.append)  # fmt: skip
    assert kept.env.kwargs == {"success_reward": 10.0, "g": 9.81} and len(warnings) == 1
    same = load_config(CONFIGS / "peg-in-hole-fast.yaml", ["env.id=lap-joint"], warn=warnings.append)
    assert same.env.kwargs == {"preset": "fast"} and len(warnings) == 1


def test_accepted_kwargs_reads_the_constructor():
    assert {"g", "render_mode", "max_episode_steps"} <= accepted_kwargs("Pendulum-v1")
    assert "success_reward" in accepted_kwargs("point-insertion")
    assert split_kwargs("Pendulum-v1", {"g": 9.8, "preset": "fast"}) == ({"g": 9.8}, ["preset"])
    with pytest.raises(ValueError, match="unknown environment 'NoSuchEnv-v9'"):
        accepted_kwargs("NoSuchEnv-v9")


def test_demo_settings_follow_the_structure():
    # No demos preloaded: demos.count 0 and a files source without a path are fine.
    cfg = load_config(None, ["replay.structure=none", "demos.count=0", "demos.source=files"])
    assert cfg.demos.count == 0
    with pytest.raises(ConfigError, match="demos.count must be >= 1 when replay.structure is 'one_shot_all'"):
        load_config(None, ["replay.structure=one_shot_all", "demos.count=0"])
    with pytest.raises(ConfigError, match="demos.path must name a directory"):
        load_config(None, ["replay.structure=all_shots_all", "demos.source=files"])
