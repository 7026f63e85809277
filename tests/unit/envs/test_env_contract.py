"""What every der task promises a learner, checked the same way for the three of them (point-insertion,
peg-in-hole, lap-joint): gymnasium's own env checker, the 13-D observation and 6-D action in [-1, 1],
a registered alias, the same episode for the same seed, truncation at max_episode_steps, its own
physics (closing one env leaves another running), RGB frames, and that a random policy almost never
succeeds.
The physics each task adds (chamfers, jams, friction, safety stops) is tested in its own file."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from shared.envs import ALIASES, make_env

pytestmark = pytest.mark.unit

TASKS = ("point-insertion", "peg-in-hole", "lap-joint")
# Random episodes each: point-insertion's are cheap (a kinematic model); a Bullet episode takes ~1-3 s.
RANDOM_EPISODES = {"point-insertion": 300, "peg-in-hole": 30, "lap-joint": 30}


def make(task: str, **kw):
    return make_env(task, **kw).unwrapped


@pytest.mark.parametrize("task", TASKS)
def test_gymnasiums_env_checker_passes(task):
    env = make(task)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("task", TASKS)
def test_registered_alias_spaces_and_first_observation(task):
    assert task in ALIASES and ALIASES[task].startswith("der/")
    env = make_env(task)
    try:
        assert env.observation_space.shape == (13,) and env.observation_space.dtype == np.float32
        assert env.action_space.shape == (6,)
        np.testing.assert_array_equal(env.action_space.low, -1.0)
        np.testing.assert_array_equal(env.action_space.high, 1.0)
        obs, info = env.reset(seed=0)
        assert obs.dtype == np.float32 and obs.shape == (13,) and env.observation_space.contains(obs)
        assert info["is_success"] is False
    finally:
        env.close()


def trace(env, seed: int, actions: np.ndarray) -> bytes:
    """Observations and rewards of one episode under fixed actions, as bytes."""
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, reward, term, trunc, _ = env.step(a)
        out += [obs, np.atleast_1d(np.float32(reward))]
        if term or trunc:
            break
    return np.concatenate(out).tobytes()


@pytest.mark.parametrize("task", TASKS)
def test_the_same_seed_gives_the_same_episode_bit_for_bit(task):
    actions = np.random.default_rng(0).uniform(-1, 1, size=(40, 6)).astype(np.float32)
    actions[:, 2] = -1.0  # descend, so there is contact
    a, b = make(task), make(task)
    try:
        first = trace(a, 123, actions)
        trace(b, 7, actions)  # another episode before: b's next one starts after a reset
        assert trace(b, 123, actions) == first
        assert trace(a, 124, actions) != first
    finally:
        a.close()
        b.close()


@pytest.mark.parametrize("task", TASKS)
def test_an_episode_is_truncated_at_max_episode_steps(task):
    env = make_env(task, max_episode_steps=7)
    try:
        env.reset(seed=0)
        zero = np.zeros(6, dtype=np.float32)
        for i in range(7):
            _, _, term, trunc, _ = env.step(zero)
            assert not term and trunc == (i == 6)
    finally:
        env.close()


@pytest.mark.parametrize("task", ["peg-in-hole", "lap-joint"])
def test_each_bullet_env_has_its_own_physics_client(task):
    import pybullet as p

    a, b = make(task), make(task)
    assert a._cid != b._cid
    a.close()
    assert not p.isConnected(physicsClientId=a._cid if a._cid >= 0 else 10_000)
    b.reset(seed=1)  # b is unaffected by a's close
    b.step(np.array([0, 0, -1, 0, 0, 0], dtype=np.float32))
    b.close()


@pytest.mark.parametrize("task", ["peg-in-hole", "lap-joint"])
def test_each_bullet_env_renders_rgb_frames(task):
    env = make(task, render_mode="rgb_array", render_size=(64, 48))
    try:
        env.reset(seed=0)
        img = env.render()
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert img.std() > 0
    finally:
        env.close()


@pytest.mark.parametrize("task", TASKS)
def test_a_random_policy_rarely_succeeds(task):
    env = make(task)
    rng = np.random.default_rng(0)
    n, wins = RANDOM_EPISODES[task], 0
    try:
        for seed in range(n):
            env.reset(seed=seed)
            while True:
                _, _, term, trunc, info = env.step(rng.uniform(-1, 1, size=6).astype(np.float32))
                if term or trunc:
                    break
            wins += bool(info["is_success"])
    finally:
        env.close()
    assert wins / n <= 0.02
