"""lap-joint PyBullet env (fast preset mostly) and its scripted demonstrator."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shared.envs import ALIASES, LAP_JOINT_ID, make_env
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


def test_env_checker_passes():
    env = LapJointEnv()
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_registered_alias_and_spaces():
    assert ALIASES["lap-joint"] == LAP_JOINT_ID
    env = make_env("lap-joint", variant=0)
    try:
        assert env.observation_space.shape == (13,)
        assert env.action_space.shape == (6,)
        assert env.observation_space.dtype == np.float32
        obs, info = env.reset(seed=0)
        assert obs.dtype == np.float32 and obs.shape == (13,)
        assert env.observation_space.contains(obs)
        assert info["is_success"] is False and info["safety_stop"] is False
        assert env.unwrapped.clearance == pytest.approx(0.000254)
    finally:
        env.close()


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


def test_own_physics_clients_closed():
    import pybullet as p

    a, b = LapJointEnv(), LapJointEnv()
    assert a._cid != b._cid
    a.close()
    assert not p.isConnected(physicsClientId=a._cid if a._cid >= 0 else 10_000)
    b.reset(seed=1)  # b is unaffected by a's close
    b.step(DOWN)
    b.close()


def test_same_seed_bit_identical():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(60, 6)).astype(np.float32)
    actions[:, 2] = -1.0  # descend so there is contact

    def trace(env):
        obs, _ = env.reset(seed=123)
        out = [obs]
        for a in actions:
            obs, _, term, trunc, _ = env.step(a)
            out.append(obs)
            if term or trunc:
                break
        return np.stack(out)

    e1, e2 = LapJointEnv(), LapJointEnv()
    try:
        t1 = trace(e1)
        trace(e2)  # an episode before, so e2's second trace comes after a reset
        t2 = trace(e2)
        assert t1.shape == t2.shape
        assert t1.tobytes() == t2.tobytes()
        assert np.abs(t1[:, 7:]).max() > 0  # forces actually occurred
        o_other, _ = e1.reset(seed=124)
        assert e1.goal_pos != e2.goal_pos or e1.goal_yaw != e2.goal_yaw
        assert o_other.shape == (13,)
    finally:
        e1.close()
        e2.close()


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


def test_truncates_at_max_steps():
    env = LapJointEnv(max_episode_steps=5)
    try:
        env.reset(seed=0)
        out = press(env, np.zeros(6, dtype=np.float32), 10)
        assert out[3] and not out[2]
        assert env._steps == 5
    finally:
        env.close()


def test_render_rgb_array():
    env = LapJointEnv(render_mode="rgb_array", render_size=(64, 48))
    try:
        env.reset(seed=0)
        img = env.render()
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert img.std() > 0
    finally:
        env.close()


def test_random_policy_rarely_succeeds():
    env = LapJointEnv()
    rng = np.random.default_rng(0)
    n, succ = 30, 0
    try:
        for s in range(n):
            env.reset(seed=s)
            while True:
                _, _, term, trunc, info = env.step(rng.uniform(-1, 1, size=6).astype(np.float32))
                if term or trunc:
                    break
            succ += info["is_success"]
    finally:
        env.close()
    assert succ / n <= 0.02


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
