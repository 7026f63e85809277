"""n-step returns against hand-computed values, streaming vs batch, noise schedule, fragments."""

from __future__ import annotations

import numpy as np
import pytest

from services.actor.rollout import FragmentBuffer, OUNoise, per_worker_noise_scale, per_worker_steps
from shared.nstep import NStepAccumulator, nstep_episode
from shared.protocol.transitions import COLUMNS, concat_columns, empty_columns, num_rows

pytestmark = pytest.mark.unit

N, GAMMA = 3, 0.9


def _episode(steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """obs_t = [t], action_t = [10 + t], reward_t = t + 1."""
    obs = np.arange(steps + 1, dtype=np.float32)[:, None]
    actions = (10 + np.arange(steps, dtype=np.float32))[:, None]
    rewards = np.arange(1, steps + 1, dtype=np.float32)
    return obs, actions, rewards


def _stream(obs, actions, rewards, terminated, n=N, gamma=GAMMA, per_push=None):
    acc = NStepAccumulator(n, gamma, obs.shape[1], actions.shape[1])
    steps = len(rewards)
    parts = []
    for t in range(steps):
        last = t == steps - 1
        out = acc.push(
            obs[t], actions[t], rewards[t], obs[t + 1], terminated and last, last and not terminated
        )
        if per_push is not None:
            per_push.append(num_rows(out))
        parts.append(out)
    assert acc.pending == 0
    return concat_columns(parts)


# Rewards 1..5, n = 3, gamma = 0.9, written out by hand:
#   t=0: 1 + 0.9*2 + 0.81*3 = 5.23    next obs 3, discount 0.729
#   t=1: 2 + 0.9*3 + 0.81*4 = 7.94    next obs 4, discount 0.729
#   t=2: 3 + 0.9*4 + 0.81*5 = 10.65   next obs 5, discount 0.729  (window reaches the last step)
#   t=3: 4 + 0.9*5          = 8.5     next obs 5, discount 0.81
#   t=4: 5                  = 5.0     next obs 5, discount 0.9
HAND_REWARD = [5.23, 7.94, 10.65, 8.5, 5.0]
HAND_NEXT_OBS = [3, 4, 5, 5, 5]
HAND_DISCOUNT = [0.729, 0.729, 0.729, 0.81, 0.9]


@pytest.mark.parametrize("terminated", [True, False])
@pytest.mark.parametrize("batch", [True, False])
def test_nstep_hand_computed(terminated: bool, batch: bool) -> None:
    obs, actions, rewards = _episode(5)
    per_push: list[int] = []
    if batch:
        cols = nstep_episode(obs, actions, rewards, terminated, N, GAMMA)
    else:
        cols = _stream(obs, actions, rewards, terminated, per_push=per_push)
        assert per_push == [0, 0, 1, 1, 3]
    np.testing.assert_allclose(cols["reward"], HAND_REWARD, rtol=1e-6)
    np.testing.assert_allclose(cols["next_obs"][:, 0], HAND_NEXT_OBS)
    np.testing.assert_allclose(cols["discount"], HAND_DISCOUNT, rtol=1e-6)
    np.testing.assert_array_equal(cols["obs"][:, 0], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(cols["action"][:, 0], [10, 11, 12, 13, 14])
    # Terminated: the last three windows reach the terminal step. Truncated: nothing is done, all bootstrap.
    np.testing.assert_array_equal(cols["done"], [0, 0, 1, 1, 1] if terminated else [0, 0, 0, 0, 0])
    assert all(cols[k].dtype == np.float32 for k in COLUMNS)


@pytest.mark.parametrize("terminated", [True, False])
def test_episode_shorter_than_n(terminated: bool) -> None:
    # Rewards [1, 2]: t=0: 1 + 0.9*2 = 2.8 (discount 0.81); t=1: 2 (discount 0.9); both next obs 2.
    obs, actions, rewards = _episode(2)
    for cols in (
        nstep_episode(obs, actions, rewards, terminated, N, GAMMA),
        _stream(obs, actions, rewards, terminated),
    ):
        np.testing.assert_allclose(cols["reward"], [2.8, 2.0], rtol=1e-6)
        np.testing.assert_allclose(cols["discount"], [0.81, 0.9], rtol=1e-6)
        np.testing.assert_array_equal(cols["next_obs"][:, 0], [2, 2])
        np.testing.assert_array_equal(cols["done"], [1.0, 1.0] if terminated else [0.0, 0.0])


def test_one_step_episode_and_empty_episode() -> None:
    obs, actions, rewards = _episode(1)
    cols = nstep_episode(obs, actions, rewards, True, N, GAMMA)
    np.testing.assert_allclose(cols["reward"], [1.0])
    np.testing.assert_allclose(cols["discount"], [0.9], rtol=1e-6)
    np.testing.assert_array_equal(cols["done"], [1.0])
    empty = nstep_episode(np.zeros((1, 4)), np.zeros((0, 2)), np.zeros(0), True, N, GAMMA)
    assert num_rows(empty) == 0 and empty["obs"].shape == (0, 4)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
@pytest.mark.parametrize("terminated", [True, False])
def test_streaming_equals_batch(n: int, terminated: bool) -> None:
    rng = np.random.default_rng(n)
    for steps in (1, 2, n, n + 1, 17):
        obs = rng.standard_normal((steps + 1, 4)).astype(np.float32)
        actions = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
        rewards = rng.standard_normal(steps).astype(np.float32)
        stream = _stream(obs, actions, rewards, terminated, n=n, gamma=0.99)
        batch = nstep_episode(obs, actions, rewards, terminated, n, 0.99)
        for k in COLUMNS:
            np.testing.assert_array_equal(stream[k], batch[k], err_msg=f"{k} steps={steps}")


def test_accumulator_restarts_cleanly_after_episode_end() -> None:
    obs, actions, rewards = _episode(5)
    acc = NStepAccumulator(N, GAMMA, 1, 1)
    first = concat_columns(
        [acc.push(obs[t], actions[t], rewards[t], obs[t + 1], t == 4, False) for t in range(5)]
    )
    second = concat_columns(
        [acc.push(obs[t], actions[t], rewards[t], obs[t + 1], t == 4, False) for t in range(5)]
    )
    for k in COLUMNS:
        np.testing.assert_array_equal(first[k], second[k])


def test_nstep_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n:"):
        NStepAccumulator(0, 0.9, 1, 1)
    with pytest.raises(ValueError, match="gamma:"):
        nstep_episode(*_episode(2), True, 3, 1.5)
    obs, actions, rewards = _episode(3)
    with pytest.raises(ValueError, match="episode:"):
        nstep_episode(obs[:-1], actions, rewards, True, 3, 0.9)


def test_noise_scale_formula() -> None:
    assert per_worker_noise_scale(0.1, 0, 1) == pytest.approx(0.04)
    assert per_worker_noise_scale(0.1, 0, 5) == pytest.approx(0.1 * 0.4)
    assert per_worker_noise_scale(0.1, 4, 5) == pytest.approx(0.1 * 0.4**8)
    assert per_worker_noise_scale(0.1, 2, 5) == pytest.approx(0.1 * 0.4**4.5)
    scales = [per_worker_noise_scale(1.0, i, 30) for i in range(30)]
    assert np.all(np.diff(scales) < 0)
    with pytest.raises(ValueError, match="worker_index"):
        per_worker_noise_scale(0.1, 5, 5)


def test_ou_noise_recursion_and_reset() -> None:
    noise = OUNoise(3, theta=0.15, sigma=0.2, scale=0.5, rng=np.random.default_rng(7))
    normals = np.random.default_rng(7).standard_normal((4, 3))
    state = np.zeros(3)
    for z in normals:
        state = state - 0.15 * state + 0.2 * z
        np.testing.assert_allclose(noise.sample(), 0.5 * state, rtol=1e-6)
    noise.reset()
    np.testing.assert_array_equal(noise.state, np.zeros(3))


def _rows(start: int, count: int) -> dict[str, np.ndarray]:
    cols = empty_columns(2, 1, count)
    cols["reward"][:] = np.arange(start, start + count)
    return cols


def test_fragments_have_exact_size_and_keep_order() -> None:
    buf = FragmentBuffer(4)
    out = []
    start = 0
    for count in (1, 2, 0, 6, 3):
        out += buf.add(_rows(start, count))
        start += count
    assert [num_rows(f) for f in out] == [4, 4, 4]
    assert buf.pending_rows == 0
    assert buf.flush() is None
    np.testing.assert_array_equal(concat_columns(out)["reward"], np.arange(12))
    buf.add(_rows(12, 3))
    rest = buf.flush()
    assert rest is not None and num_rows(rest) == 3
    np.testing.assert_array_equal(rest["reward"], [12, 13, 14])
    assert buf.flush() is None


def test_fragment_buffer_copies_input() -> None:
    buf = FragmentBuffer(2)
    cols = _rows(0, 1)
    buf.add(cols)
    cols["reward"][:] = 99
    (fragment,) = buf.add(_rows(1, 1))
    np.testing.assert_array_equal(fragment["reward"], [0, 1])


def test_gaussian_noise_is_independent_with_the_given_std():
    from services.actor.rollout import GaussianNoise

    noise = GaussianNoise(6, scale=0.2, rng=np.random.default_rng(0))
    draws = np.stack([noise.sample() for _ in range(20_000)])
    assert draws.dtype == np.float32 and draws.shape == (20_000, 6)
    np.testing.assert_allclose(draws.std(axis=0), 0.2, rtol=0.05)
    lag1 = np.corrcoef(draws[:-1, 0], draws[1:, 0])[0, 1]
    assert abs(lag1) < 0.05  # unlike OU, no correlation between steps
    with pytest.raises(ValueError, match="scale"):
        GaussianNoise(6, scale=-1.0)


@pytest.mark.parametrize(("total", "workers", "share"), [(2000, 2, 1000), (2000, 30, 67), (800, 30, 27),
                                                         (0, 7, 0), (5, 10, 1), (1000, 1, 1000)])  # fmt: skip
def test_a_workers_share_of_an_actor_budget_keeps_the_total_whatever_the_workers(total, workers, share):
    assert per_worker_steps(total, workers) == share
    assert total <= share * workers < total + workers  # the whole budget, at most one step each over
    assert per_worker_steps(0, 3, least=1) == 1
    with pytest.raises(ValueError, match="num_workers"):
        per_worker_steps(10, 0)


def test_weights_are_due_by_steps_or_by_age_whichever_comes_first() -> None:
    from services.actor.rollout import weights_due

    assert not weights_due(399, 29.9, 400, 30.0)
    assert weights_due(400, 0.0, 400, 30.0)  # its share of actor.weight_sync_steps
    assert weights_due(3, 30.0, 400, 30.0)  # a slow worker: actor.weight_sync_s
    assert not weights_due(3, 1e6, 400, None)  # by steps only
    # A worker paced at 5 steps/s with a share of 400: by steps every 80 s, by age every 30 s.
    steps_per_s, share, pulls = 5, 400, 0
    last_step = last_t = 0
    for step in range(1, 5 * 300 + 1):
        t = step / steps_per_s
        if weights_due(step - last_step, t - last_t, share, 30.0):
            pulls, last_step, last_t = pulls + 1, step, t
    assert pulls == 10
