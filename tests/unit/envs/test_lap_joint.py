"""lap-joint PyBullet env (fast preset mostly) and its scripted demonstrator."""

from __future__ import annotations

import numpy as np
import pytest

from shared.envs import make_env
from shared.envs.lap_joint import LapJointEnv
from shared.envs.lap_joint_scripted import ScriptedLapJoint, run_episode

pytestmark = pytest.mark.unit

DOWN = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)


def nominal(**kw) -> LapJointEnv:
    """A lap-joint env whose ground timber is not randomised (goal at the world origin)."""
    return LapJointEnv(ground_xy_range=0.0, ground_yaw_range=(0.0, 0.0), **kw)


def press(env: LapJointEnv, action: np.ndarray, steps: int):
    out = None
    for _ in range(steps):
        out = env.step(action)
        if out[2] or out[3]:
            break
    return out


def test_variant_sets_the_clearance():
    assert LapJointEnv(variant=0).clearance == pytest.approx(0.000254)
    assert LapJointEnv(variant=3).clearance == pytest.approx(0.003254)


def test_presets_and_bad_kwargs():
    fast, paper = LapJointEnv(preset="fast"), LapJointEnv(preset="paper")
    try:
        assert paper.sim_steps_per_action == 1 and paper.max_episode_steps == 4000
        assert paper.max_vel == 0.01 and paper.max_rad == 0.01
        assert fast.sim_steps_per_action > 1 and fast.max_episode_steps <= 500
        # Both presets can cover the start height within an episode.
        for e in (fast, paper):
            reach = e.max_vel * e.time_step * e.sim_steps_per_action * e.max_episode_steps
            assert reach > 2 * e.init_height
    finally:
        fast.close()
        paper.close()
    for kw in ({"preset": "slow"}, {"variant": 4}, {"render_mode": "human"}):
        with pytest.raises(ValueError):
            LapJointEnv(**kw)


def test_randomisation_ranges():
    env = LapJointEnv()
    try:
        for s in range(20):
            env.reset(seed=s)
            assert -np.radians(2.0) <= env.goal_yaw <= 0.0
            assert abs(env.goal_pos[0]) <= 0.002 and abs(env.goal_pos[1]) <= 0.002
    finally:
        env.close()


def test_press_on_ground_top_gives_upward_force():
    env = nominal()
    try:
        env.reset(seed=0)
        # 50 mm along the ground timber, off the notch: the held piece lands on the ground's top face.
        env.set_held_pose((0.05, 0.0, 0.025))
        obs, _, term, _, info = press(env, DOWN, 40)
        assert not term
        assert obs[2] == pytest.approx(env.depth, abs=2e-4)  # resting on the top face
        fz = float(obs[9])
        assert fz > 0
        assert fz == pytest.approx(env.max_force, rel=0.1)
        assert abs(obs[7]) < 0.1 * fz and abs(obs[8]) < 0.1 * fz
        assert info["contact_force"] == pytest.approx(env.max_force, rel=0.1)
    finally:
        env.close()


@pytest.mark.parametrize("variant", [0, 1])
def test_lateral_offset_jams(variant):
    env = nominal(variant=variant)
    try:
        env.reset(seed=0)
        env.set_held_pose((0.002, 0.0, 0.025))
        obs, _, term, _, info = press(env, DOWN, 80)
        assert not info["is_success"]
        assert obs[2] > env.depth - 0.001  # stuck on the ground's top face, far from the goal depth
        assert obs[9] > 0.5 * env.max_force
    finally:
        env.close()


def test_aligned_piece_descends_to_goal():
    env = nominal(variant=1)
    try:
        env.reset(seed=0)
        obs, _, term, _, info = press(env, DOWN, 200)
        assert term and info["is_success"] and not info["safety_stop"]
        assert obs[2] < env.success_eps
    finally:
        env.close()


def test_safety_stop():
    env = nominal(safety_force=50.0)
    try:
        env.reset(seed=0)
        env.set_held_pose((0.05, 0.0, 0.02))
        obs, r, term, trunc, info = press(env, DOWN, 40)
        assert term and not trunc
        assert info["safety_stop"] and not info["is_success"]
        assert r == pytest.approx(-info["distance"] * (1 + env.max_episode_steps - env._steps))
    finally:
        env.close()


def test_scripted_demonstrator_fast():
    env = make_env("lap-joint")
    policy = ScriptedLapJoint(env)
    n = 200
    try:
        results = [run_episode(env, seed=1000 + s, policy=policy) for s in range(n)]
    finally:
        env.close()
    rate = sum(r["success"] for r in results) / n
    assert rate >= 0.95, results
    assert not any(r["safety_stop"] for r in results)


def test_scripted_demonstrator_paper_preset():
    env = LapJointEnv(preset="paper")
    n = 100
    try:
        results = [run_episode(env, seed=s) for s in range(n)]
    finally:
        env.close()
    rate = sum(r["success"] for r in results) / n
    assert rate >= 0.95, results


def test_domain_randomisation_off_by_default_reproducible_when_on():
    plain, dr1, dr2 = (
        LapJointEnv(),
        LapJointEnv(domain_randomization=True),
        LapJointEnv(domain_randomization=True),
    )
    try:
        o_plain, _ = plain.reset(seed=5)
        assert np.all(o_plain[7:] == 0.0)
        assert plain.dr.ft_noise == (0.0, 0.0) and plain._episode_friction == plain.friction
        runs = []
        for env in (dr1, dr2):
            obs, _ = env.reset(seed=5)
            trace = [obs] + [env.step(DOWN)[0] for _ in range(30)]
            runs.append(np.stack(trace))
        assert runs[0].tobytes() == runs[1].tobytes()  # same seed, same noisy episode
        assert np.any(runs[0][0, 7:] != 0.0)  # bias and noise on the F/T channels
        assert abs(dr1._episode_friction / dr1.friction - 1.0) <= 0.1
        assert np.abs(runs[0][0, :3] - o_plain[:3]).max() < 0.01
    finally:
        for e in (plain, dr1, dr2):
            e.close()
    with pytest.raises(ValueError, match="pose_noise"):
        LapJointEnv(pose_noise=(-1.0, 0.0))
