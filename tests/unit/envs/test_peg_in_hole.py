"""peg-in-hole PyBullet env (KUKA iiwa, chamfered hole) and its scripted demonstrator."""

from __future__ import annotations

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from shared.envs.demonstrators import HumanLike
from shared.envs.peg_in_hole import PegInHoleEnv
from shared.envs.peg_in_hole_scripted import ScriptedPegInHole
from shared.envs.quat import quat_angle as _quat_angle
from shared.envs.quat import yaw_quat

pytestmark = pytest.mark.unit

DOWN = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)
PLUS_X = np.array([1, 0, 0, 0, 0, 0], dtype=np.float32)


def aligned(**kw) -> PegInHoleEnv:
    """A peg-in-hole env whose peg starts aligned with the hole (initial yaw 0)."""
    return PegInHoleEnv(init_yaw_range=(0.0, 0.0), **kw)


def drive(env: PegInHoleEnv, action: np.ndarray, steps: int):
    out = None
    for _ in range(steps):
        out = env.step(action)
        if out[2] or out[3]:
            break
    return out


def episode(env: PegInHoleEnv, seed: int, policy) -> dict:
    obs, _ = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset()
    while True:
        obs, _, term, trunc, info = env.step(policy(obs))
        if term or trunc:
            return info


def test_hole_clearance_chamfer_rewards_and_start():
    env = PegInHoleEnv()
    try:
        obs, _ = env.reset(seed=0)
        # Sub-millimetre clearance per side (FACTS.md: 0.75 / 0.56 mm), a chamfer, the paper's rewards.
        clear = [h - p for h, p in zip(env.hole_half, env.peg_half, strict=True)]
        assert all(0.0003 < c < 0.001 for c in clear), clear
        assert env.chamfer > 0 and env.success_reward == 1000.0 and env.success_eps == 0.005
        # The tip starts on the hole axis, init_height above the mouth.
        assert obs[:3] == pytest.approx([0.0, 0.0, env.hole_depth + env.init_height], abs=1e-4)
    finally:
        env.close()


def test_presets_and_bad_kwargs():
    fast, paper = PegInHoleEnv(preset="fast"), PegInHoleEnv(preset="paper")
    try:
        assert paper.sim_steps_per_action == 1 and paper.max_episode_steps == 4000
        assert paper.max_vel == 0.01
        assert fast.sim_steps_per_action > 1 and fast.max_episode_steps <= 500
        for e in (fast, paper):
            t = e.time_step * e.sim_steps_per_action * e.max_episode_steps
            # Time to turn the worst case 45 degrees and to descend init_height + hole_depth, with room.
            assert e.max_rad * t > 1.5 * math.pi / 4
            assert e.max_vel * t > 2 * (e.init_height + e.hole_depth)
    finally:
        fast.close()
        paper.close()
    for kw in ({"preset": "slow"}, {"render_mode": "human"}, {"hole_depth": 0.1}, {"max_force": 0.0},
               {"ft_noise": (1.0,)}, {"friction_jitter": 1.5}):  # fmt: skip
        with pytest.raises(ValueError):
            PegInHoleEnv(**kw)


def test_domain_randomisation_keeps_the_same_seed_the_same_episode():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 6)).astype(np.float32)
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

    plain = PegInHoleEnv()
    e2, e3 = PegInHoleEnv(domain_randomization=True), PegInHoleEnv(domain_randomization=True)
    try:
        t1 = trace(plain)
        assert np.abs(t1[:, 7:]).max() > 0  # forces actually occurred
        trace(e3)
        assert trace(e2).tobytes() == trace(e3).tobytes()
        assert trace(e2).tobytes() != t1.tobytes()
    finally:
        for e in (plain, e2, e3):
            e.close()


def test_initial_yaw_is_uniform_over_the_circle_and_the_arm_starts_alike():
    env = PegInHoleEnv()
    try:
        yaws, starts = [], []
        for s in range(40):
            obs, _ = env.reset(seed=s)
            q = obs[3:7]
            yaws.append(2.0 * math.atan2(float(q[2]), float(q[3])) % (2 * math.pi))
            starts.append(env.joint_positions())
        quadrants = {int(y // (math.pi / 2)) for y in yaws}
        assert quadrants == {0, 1, 2, 3}
        # The peg's yaw is its angle in the gripper: the arm's start configuration is the same.
        assert np.ptp(np.asarray(starts), axis=0).max() < 1e-6
    finally:
        env.close()


def test_press_on_rim_gives_upward_force_and_sliding_friction_opposes_motion():
    env = aligned()
    try:
        env.reset(seed=0)
        drive(env, PLUS_X, 30)  # 30 mm off the axis: above the block's top face, beside the hole
        obs, _, term, _, info = drive(env, DOWN, 40)
        assert not term
        assert obs[2] == pytest.approx(env.hole_depth, abs=3e-4)  # resting on the top face
        fz = float(obs[9])
        assert fz == pytest.approx(env.max_force, rel=0.1)  # the wrist's force limit
        assert abs(obs[7]) < 0.1 * fz and abs(obs[8]) < 0.1 * fz
        assert info["contact_force"] == pytest.approx(env.max_force, rel=0.1)
        slide = np.array([0.5, 0, -0.3, 0, 0, 0], dtype=np.float32)
        fx = [float(drive(env, slide, 1)[0][7]) for _ in range(6)]
        assert max(fx) < -5.0  # friction on the peg points against its +x motion
        # Torque about the sensor (100 mm above the tip): tau_y = r_z * f_x - r_x * f_z with r_z = -0.1
        # and the contacts somewhere on the tip face, |r_x| <= half the peg's width.
        obs = drive(env, slide, 1)[0]
        assert abs(obs[11] - (-env.peg_length * obs[7])) <= env.peg_half[0] * abs(obs[9]) + 0.05
    finally:
        env.close()


def test_chamfer_guides_a_2mm_offset_in_and_a_straight_hole_jams():
    results = {}
    for chamfer in (0.003, 0.0):
        env = aligned(chamfer=chamfer)
        try:
            env.reset(seed=0)
            drive(env, PLUS_X, 2)  # 2 mm lateral offset
            drive(env, np.zeros(6, dtype=np.float32), 3)  # let the arm settle on its target
            assert env.peg_pose()[0][0] == pytest.approx(0.002, abs=3e-4)
            obs, _, term, _, info = drive(env, DOWN, 150)
            results[chamfer] = (info["is_success"], float(obs[2]), float(obs[9]))
        finally:
            env.close()
    guided, straight = results[0.003], results[0.0]
    assert guided[0], guided
    assert not straight[0] and straight[1] > 0.039 and straight[2] > 50.0, straight  # stuck on the rim


def test_misaligned_yaw_jams_at_the_mouth():
    env = PegInHoleEnv(init_yaw_range=(math.radians(10), math.radians(10)))
    try:
        env.reset(seed=0)
        obs, _, _, _, info = drive(env, DOWN, 150)
        assert not info["is_success"] and obs[2] > env.hole_depth - env.chamfer - 0.001
    finally:
        env.close()


def test_safety_stop():
    env = aligned(safety_force=50.0)
    try:
        env.reset(seed=0)
        drive(env, PLUS_X, 30)
        obs, r, term, trunc, info = drive(env, DOWN, 40)
        assert term and not trunc
        assert info["safety_stop"] and not info["is_success"]
        # The rest of the episode is charged at once, at the distance of the stop.
        assert r == pytest.approx(-info["distance"] * (1 + env.max_episode_steps - env._steps))
    finally:
        env.close()


def _discounted(rewards: list[float], gamma: float) -> float:
    return float(sum(r * gamma**t for t, r in enumerate(rewards)))


def test_a_safety_stop_is_never_a_shortcut():
    """Press into the box until the stop; the same episode with no force limit, holding still from that
    step on (an option the agent always has), is worth at least as much, discounted or not."""
    actions = [PLUS_X] * 30 + [DOWN] * 40
    crash, hold = aligned(safety_force=50.0), aligned(safety_force=1e9)
    try:
        crash.reset(seed=0)
        hold.reset(seed=0)
        r_crash, r_hold = [], []
        for a in actions:
            _, r, term, _, info = crash.step(a)
            r_crash.append(r)
            if term:
                break
        assert info["safety_stop"]
        k = len(r_crash)
        for t in range(hold.max_episode_steps):
            _, r, term, trunc, _ = hold.step(actions[t] if t < k else np.zeros(6, np.float32))
            r_hold.append(r)
            if term or trunc:
                break
        assert not term and len(r_hold) == hold.max_episode_steps  # held still to the step limit
        np.testing.assert_allclose(r_crash[:-1], r_hold[: k - 1])  # the same episode up to the stop
        # Before the fix, the stop saved the rest of the episode's -d: 0.05+ per step for 130 steps.
        assert sum(r_crash) <= sum(r_hold) + 1e-3 * abs(sum(r_hold))
        for gamma in (0.99, 0.999):
            assert _discounted(r_crash, gamma) < _discounted(r_hold, gamma)
    finally:
        crash.close()
        hold.close()


def test_truncates_at_max_steps_and_respects_joint_limits():
    env = PegInHoleEnv(max_episode_steps=30)
    rng = np.random.default_rng(1)
    try:
        env.reset(seed=0)
        lower, upper = env.joint_limits()
        steps = 0
        for _ in range(30):
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
            steps += 1
            q = env.joint_positions()
            assert all(lo - 1e-3 <= v <= u + 1e-3 for v, lo, u in zip(q, lower, upper, strict=True))
            if term or trunc:
                break
        assert trunc and steps == 30
    finally:
        env.close()


def test_orientation_distance_uses_the_90_degree_symmetry():
    env = aligned()
    try:
        env.reset(seed=0)
        for k in range(4):
            q = yaw_quat(k * math.pi / 2 + 0.1)
            assert env._distance((0.0, 0.0, 0.0), q) == pytest.approx(env.orientation_weight * 0.1, rel=1e-6)
        assert _quat_angle(yaw_quat(0.0), yaw_quat(math.pi / 4)) == pytest.approx(math.pi / 4)
        assert env._distance((0, 0, 0), yaw_quat(math.pi / 4)) == pytest.approx(0.05 * math.pi / 4)
    finally:
        env.close()


def test_domain_randomisation_changes_readings_only_when_on():
    plain, dr = aligned(), aligned(domain_randomization=True)
    try:
        o_plain, _ = plain.reset(seed=3)
        o_dr, _ = dr.reset(seed=3)
        assert np.all(o_plain[7:] == 0.0)  # no contact, no noise: exact zeros
        assert np.any(o_dr[7:] != 0.0)  # bias and noise on the F/T channels
        assert np.abs(o_dr[:3] - o_plain[:3]).max() < 0.01  # pose noise is millimetres
        assert dr.ft_noise == (0.5, 0.05) and dr.ft_bias == (2.0, 0.2) and dr.friction_jitter == 0.1
    finally:
        plain.close()
        dr.close()


def scripted_episodes(preset: str, seeds: list[int]) -> list[tuple[bool, bool]]:
    """(is_success, safety_stop) of the noisy scripted demonstrator's episode for each seed, in one env."""
    env = PegInHoleEnv(preset=preset)
    try:
        out = []
        for s in seeds:
            policy = HumanLike(ScriptedPegInHole(env), noise_std=0.1, pause_prob=0.05, seed=s)
            info = episode(env, 1000 + s, policy)
            out.append((bool(info["is_success"]), bool(info["safety_stop"])))
        return out
    finally:
        env.close()


@pytest.mark.parametrize("preset", ["fast", "paper"])
def test_scripted_demonstrator_succeeds_in_95_percent(preset):
    # 100 episodes in two spawned processes (every other seed each), so both cores of a CI machine work.
    n = 100
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        chunks = list(
            pool.map(scripted_episodes, [preset, preset], [list(range(0, n, 2)), list(range(1, n, 2))])
        )
    results = [r for chunk in chunks for r in chunk]
    assert len(results) == n
    rate = sum(ok for ok, _ in results) / n
    assert rate >= 0.95, rate
    assert not any(stop for _, stop in results)
