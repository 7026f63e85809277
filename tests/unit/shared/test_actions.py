"""Policy units [-1, 1] <-> an env's action bounds (shared/actions.py), and how demos and workers use them."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces

from shared.actions import ActionScaler
from shared.config import load_config
from shared.spec import env_info, human_demos

pytestmark = pytest.mark.unit


def test_maps_bounds_both_ways_against_the_affine_formula():
    low, high = np.array([-2.0, 0.0, 10.0]), np.array([2.0, 1.0, 30.0])
    s = ActionScaler(low, high)
    a = np.array([[-1.0, -1.0, -1.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, -0.5, 0.25]])
    naive = low + (a + 1.0) / 2.0 * (high - low)
    np.testing.assert_allclose(s.to_env(a), naive, rtol=1e-6)
    np.testing.assert_allclose(s.from_env(naive), a, atol=1e-6)
    assert s.to_env(a).dtype == np.float32 and not s.identity
    # Out of range in either unit is clipped, never extrapolated.
    np.testing.assert_allclose(s.to_env(np.array([3.0, -3.0, 0.0])), [2.0, 0.0, 20.0])
    np.testing.assert_allclose(s.from_env(np.array([5.0, -1.0, 20.0])), [1.0, -1.0, 0.0])


def test_identity_for_unit_bounds_and_errors_name_the_problem():
    s = ActionScaler.for_space(spaces.Box(-1.0, 1.0, (6,), np.float32))
    a = np.linspace(-1, 1, 6).astype(np.float32)
    assert s.identity and np.array_equal(s.to_env(a), a) and np.array_equal(s.from_env(a), a)
    with pytest.raises(ValueError, match="must be bounded"):
        ActionScaler.for_space(spaces.Box(-np.inf, np.inf, (2,), np.float32))
    with pytest.raises(ValueError, match="high > low"):
        ActionScaler(np.array([0.0]), np.array([0.0]))
    with pytest.raises(ValueError, match="Box action space"):
        ActionScaler.for_space(spaces.Discrete(3))


def test_pendulum_demo_actions_are_preloaded_in_policy_units(tmp_path):
    """A demo file keeps Pendulum's torque in [-2, 2]; the shards get it in [-1, 1] like agent data."""
    from shared.demos.files import Demo, save

    torque = np.array([[2.0], [-1.0], [0.5]], np.float32)
    demo = Demo(obs=np.zeros((4, 3), np.float32), action=torque, reward=np.zeros(3, np.float32),
                task="Pendulum-v1", env_kwargs={}, source="policy", device="policy:test", seed=0,
                success=True, terminated=False, truncated=True)  # fmt: skip
    save(demo, tmp_path / "p.npz")
    cfg = load_config(None, ["env.id=Pendulum-v1", "replay.structure=all_shots_all", "demos.source=files",
                             f"demos.path={tmp_path}", "demos.count=1"])  # fmt: skip
    info = env_info(cfg.env)
    assert (info.act_low, info.act_high) == ((-2.0,), (2.0,))
    (episode,) = human_demos(cfg)
    np.testing.assert_allclose(episode["action"], [[1.0], [-0.5], [0.25]])
