"""point-insertion env, its scripted controller and demos, SuccessRule and make_env."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from shared.envs import POINT_INSERTION_ID, make_env
from shared.envs.point_insertion import PointInsertionEnv, symmetric_orientation_distance
from shared.envs.scripted import ScriptedInsertion, generate_demos, rollout
from shared.envs.success import SuccessRule

pytestmark = pytest.mark.unit

DOWN = np.array([0, 0, -1, 0, 0, 0], dtype=np.float32)


def press(env: PointInsertionEnv, action: np.ndarray, steps: int):
    out = None
    for _ in range(steps):
        out = env.step(action)
        if out[2]:
            break
    return out


@pytest.mark.parametrize("noise,pause", [(0.0, 0.0), (0.1, 0.05)])
def test_scripted_controller_succeeds(noise, pause):
    env = PointInsertionEnv()
    wins = 0
    for ep in range(100):
        ctrl = ScriptedInsertion.for_env(env, noise_std=noise, pause_prob=pause, seed=ep)
        wins += rollout(env, ctrl, seed=1000 + ep)["success"]
    assert wins >= 95


def test_success_needs_insertion_and_gives_bonus():
    env = PointInsertionEnv(success_reward=50.0)
    env.reset(seed=0)
    env.set_pose((0.0, 0.0, 0.004))
    _, reward, te, tr, info = env.step(DOWN)
    assert te and not tr and info["is_success"]
    assert reward == pytest.approx(50.0 - 0.002, abs=1e-6)


def test_pressing_off_centre_on_surface_pushes_up():
    env = PointInsertionEnv()
    env.reset(seed=0)
    e = env
    e.set_pose((0.010, 0.0, e.depth))  # resting on the surface, 10 mm off the hole axis
    obs, reward, *_ = env.step(DOWN)
    fx, fy, fz, tx, ty, tz = obs[7:].tolist()
    expected = e.stiffness * e.max_lin_vel * e.dt  # stiffness x commanded penetration = 20 N
    assert fz == pytest.approx(expected, rel=1e-4)
    assert abs(fx) < 1e-6 and abs(fy) < 1e-6
    assert obs[2] == pytest.approx(e.depth, abs=1e-7)  # held at the surface
    # The surface holds the +x part of the face: the upward force acts at +x, so the torque about y < 0.
    assert ty < 0 and abs(tx) < 1e-6
    # Half a push, half the force; sliding while pressing adds friction against the motion.
    obs, *_ = env.step(np.array([0.5, 0, -0.5, 0, 0, 0], dtype=np.float32))
    assert obs[9] == pytest.approx(expected / 2, rel=1e-4)
    assert obs[7] == pytest.approx(-e.friction * expected / 2, rel=1e-4)
    # Far from the hole the whole face rests on the surface: no lever arm.
    e.set_pose((0.045, 0.0, e.depth))
    obs, *_ = env.step(DOWN)
    assert obs[9] == pytest.approx(expected, rel=1e-4) and abs(obs[11]) < 1e-6
    # In free space there is no force.
    e.set_pose((0.0, 0.0, e.depth + 0.02))
    obs, *_ = env.step(DOWN)
    assert np.all(obs[7:] == 0)


@pytest.mark.parametrize("yaw_deg", [0.0, 1.5, 90.0, -180.0])
def test_yaw_aligned_peg_enters(yaw_deg):
    env = PointInsertionEnv()
    env.reset(seed=0)
    env.set_pose((0.0, 0.0, env.depth + 0.002), (0.0, 0.0, math.radians(yaw_deg)))
    obs, _, te, _, info = press(env, DOWN, 30)
    assert te and info["is_success"]
    assert obs[2] < 0.005


@pytest.mark.parametrize("yaw_deg", [20.0, -20.0, 70.0, 5.0])
def test_yaw_misaligned_peg_cannot_enter(yaw_deg):
    env = PointInsertionEnv()
    env.reset(seed=0)
    env.set_pose((0.0, 0.0, env.depth + 0.002), (0.0, 0.0, math.radians(yaw_deg)))
    obs, _, te, _, info = press(env, DOWN, 30)
    assert not te and not info["is_success"]
    assert obs[2] > env.depth - env.chamfer  # at most partly into the chamfer
    assert obs[9] > 0  # pushed back up
    if abs(yaw_deg) == 20.0:
        assert obs[2] == pytest.approx(env.depth, abs=1e-7)  # 20 deg: held on the surface itself


def test_chamfer_guides_and_walls_block():
    env = PointInsertionEnv()
    env.reset(seed=0)
    # 2.5 mm off axis: beyond the 1 mm clearance, within the 2 mm chamfer; pressing slides it in.
    env.set_pose((0.0025, 0.0, env.depth + 0.001))
    obs, *_ = env.step(DOWN)
    obs, *_ = env.step(DOWN)
    assert obs[7] < 0 and obs[9] > 0  # chamfer pushes towards the axis and up
    assert obs[0] < 0.0025
    obs, *_ = press(env, DOWN, 20)
    assert abs(obs[0]) <= env.clearance + 1e-9
    # Inside the hole, a sideways push meets the wall.
    env.set_pose((0.0, 0.0, 0.01))
    obs, *_ = press(env, np.array([1, 0, 0, 0, 0, 0], dtype=np.float32), 3)
    assert obs[0] == pytest.approx(env.clearance, abs=1e-7)
    assert obs[7] < 0
    # ... and so does a yaw rotation, and a tilt beyond the allowed one.
    obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 1], dtype=np.float32))
    assert obs[12] < 0
    env.set_pose((0.0, 0.0, 0.01))
    for _ in range(5):
        obs, *_ = env.step(np.array([0, 0, 0, 1, 0, 0], dtype=np.float32))
    assert 2 * math.asin(abs(float(obs[3]))) <= env.max_tilt_in_hole + 1e-5
    assert obs[10] < 0


def test_tilted_peg_cannot_enter():
    env = PointInsertionEnv()
    env.reset(seed=0)
    env.set_pose((0.0, 0.0, env.depth + 0.001), (0.15, 0.0, 0.0))
    obs, *_ = press(env, DOWN, 10)
    assert obs[2] == pytest.approx(env.depth, abs=1e-7) and obs[9] > 0


def test_orientation_distance_symmetry():
    def q(yaw):
        return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))

    assert symmetric_orientation_distance(*q(math.radians(90))) == pytest.approx(0.0, abs=1e-6)
    assert symmetric_orientation_distance(*q(math.radians(-170))) == pytest.approx(math.radians(10), abs=1e-6)
    assert symmetric_orientation_distance(*q(math.radians(45))) == pytest.approx(math.radians(45), abs=1e-6)


def test_actions_are_clipped():
    a, b = PointInsertionEnv(), PointInsertionEnv()
    a.reset(seed=5)
    b.reset(seed=5)
    big = np.array([5, -7, 3, 9, -9, 2], dtype=np.float32)
    assert np.array_equal(a.step(big)[0], b.step(np.clip(big, -1, 1))[0])


def test_generate_demos_deterministic_and_successful():
    demos = generate_demos(3, seed=11)
    again = generate_demos(3, seed=11)
    assert len(demos) == 3
    for d, e in zip(demos, again, strict=True):
        T = d["action"].shape[0]
        assert d["obs"].shape == (T + 1, 13) and d["reward"].shape == (T,)
        assert d["obs"].dtype == np.float32 and d["action"].dtype == np.float32
        assert d["success"] and d["terminated"] and not d["truncated"]
        assert d["reward"][-1] > 900
        for k in ("obs", "action", "reward"):
            assert np.array_equal(d[k], e[k])
        assert d["seed"] == e["seed"]
    assert len({d["seed"] for d in demos}) == 3
    assert not np.array_equal(demos[0]["action"][:5], demos[1]["action"][:5])
    # Replaying a demo's actions from its seed reproduces it.
    env = PointInsertionEnv()
    obs, _ = env.reset(seed=demos[0]["seed"])
    for t, act in enumerate(demos[0]["action"]):
        obs, *_ = env.step(act)
        assert np.array_equal(obs, demos[0]["obs"][t + 1])


class _NoSuccessKey(gym.Wrapper):
    """Hides info["is_success"], so SuccessRule must fall back."""

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return obs, {k: v for k, v in info.items() if k != "is_success"}

    def step(self, action):
        obs, r, te, tr, info = self.env.step(action)
        return obs, r, te, tr, {k: v for k, v in info.items() if k != "is_success"}


def _episode(env, policy, rule, seed):
    obs, _ = env.reset(seed=seed)
    rule.reset()
    te = tr = False
    while not (te or tr):
        obs, r, te, tr, info = env.step(policy(obs))
        rule.update(r, te, tr, info)
    return rule.success()


def test_success_rule_modes():
    env = PointInsertionEnv()
    ctrl = ScriptedInsertion.for_env(env)
    idle = lambda _obs: np.zeros(6, dtype=np.float32)  # noqa: E731
    for mode in ("auto", "info", "terminated"):
        assert _episode(env, ctrl.act, SuccessRule(mode), 1) is True
        assert _episode(env, idle, SuccessRule(mode), 1) is False
    hidden = _NoSuccessKey(PointInsertionEnv())
    assert _episode(hidden, ctrl.act, SuccessRule("auto"), 2) is True  # falls back to terminated
    assert _episode(hidden, ctrl.act, SuccessRule("info"), 2) is False  # env never says
    assert _episode(hidden, idle, SuccessRule("auto"), 2) is False  # truncated

    pend = gym.make("Pendulum-v1")
    rule = SuccessRule("auto")
    assert _episode(pend, lambda o: np.zeros(1, dtype=np.float32), rule, 0) is False  # truncated only
    ret = rule.episode_return
    assert rule.steps == 200 and ret < 0
    assert _episode(
        pend, lambda o: np.zeros(1, dtype=np.float32), SuccessRule("return_threshold", ret - 1), 0
    )
    assert not _episode(
        pend, lambda o: np.zeros(1, dtype=np.float32), SuccessRule("return_threshold", ret + 1), 0
    )
    pend.close()

    # Terminated and truncated on the same step is not a success under "terminated".
    rule = SuccessRule("terminated")
    rule.update(0.0, True, True, {})
    assert rule.success() is False


def test_success_rule_validates():
    with pytest.raises(ValueError, match="mode"):
        SuccessRule("sometimes")
    with pytest.raises(ValueError, match="return_threshold"):
        SuccessRule("return_threshold")
    with pytest.raises(ValueError, match="return_threshold"):
        SuccessRule("return_threshold", return_threshold="high")
    with pytest.raises(ValueError, match="return_threshold"):
        SuccessRule("info", return_threshold=3.0)


def test_make_env_aliases_and_rejects_non_box():
    env = make_env("point-insertion")
    assert env.spec.id == POINT_INSERTION_ID
    assert env.unwrapped.max_episode_steps == 100
    env.close()
    env = make_env(POINT_INSERTION_ID, success_reward=10.0)
    assert env.unwrapped.success_reward == 10.0
    env.close()
    make_env("Pendulum-v1").close()
    with pytest.raises(ValueError, match=r"action space.*1-D gymnasium.spaces.Box"):
        make_env("CartPole-v1")
    with pytest.raises(ValueError, match="unknown environment"):
        make_env("no-such-env")


def test_steps_per_second():
    import time

    env = PointInsertionEnv()
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (2000, 6)).astype(np.float32)
    t = time.perf_counter()
    for a in acts:
        _, _, te, tr, _ = env.step(a)
        if te or tr:
            env.reset()
    rate = len(acts) / (time.perf_counter() - t)
    assert rate > 2000, f"only {rate:.0f} steps/s"
