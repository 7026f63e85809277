"""n-step transitions of an episode, streamed step by step (a worker) or from the whole episode (demos,
pool episodes, the learner's integrity audit); both give the same rows. Pure numpy."""

from __future__ import annotations

from collections import deque

import numpy as np

from shared.protocol.transitions import empty_columns


def _discounted_sum(rewards: list[float], gamma: float) -> float:
    """sum_j gamma**j * r_j, accumulated back to front; shared so streaming and batch agree bit for bit."""
    total = 0.0
    for r in reversed(rewards):
        total = float(r) + gamma * total
    return total


def _check_nstep(n: int, gamma: float) -> None:
    if int(n) != n or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n}")
    if not (np.isfinite(gamma) and 0.0 <= gamma <= 1.0):
        raise ValueError(f"gamma: expected a value in [0, 1], got {gamma}")


class NStepAccumulator:
    """Streaming n-step transitions: a step is emitted once n later rewards are known or the episode ends."""

    def __init__(self, n: int, gamma: float, obs_dim: int, act_dim: int) -> None:
        _check_nstep(n, gamma)
        self.n, self.gamma, self.obs_dim, self.act_dim = int(n), float(gamma), int(obs_dim), int(act_dim)
        self._pending: deque[tuple[np.ndarray, np.ndarray, float]] = deque()
        self._next_obs: np.ndarray | None = None

    @property
    def pending(self) -> int:
        """Steps pushed but not yet emitted."""
        return len(self._pending)

    def reset(self) -> None:
        """Drop pending steps without emitting them (e.g. the episode was abandoned)."""
        self._pending.clear()
        self._next_obs = None

    def push(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> dict[str, np.ndarray]:
        """Add one env step; returns the transition columns that became ready (0..n rows)."""
        obs = np.asarray(obs, dtype=np.float32).reshape(self.obs_dim)
        action = np.asarray(action, dtype=np.float32).reshape(self.act_dim)
        self._next_obs = np.asarray(next_obs, dtype=np.float32).reshape(self.obs_dim)
        self._pending.append((obs, action, float(reward)))
        if terminated or truncated:
            # Every pending window ends on this step, so done = terminated for all of them; a truncated
            # episode keeps done = 0 and bootstraps from its last next_obs.
            out = self._emit(len(self._pending), done=bool(terminated))
            self.reset()
            return out
        if len(self._pending) == self.n:
            return self._emit(1, done=False)
        return empty_columns(self.obs_dim, self.act_dim)

    def _emit(self, count: int, done: bool) -> dict[str, np.ndarray]:
        """Pop the oldest count steps; each window runs from its step to the latest one pushed."""
        cols = empty_columns(self.obs_dim, self.act_dim, count)
        rewards = [step[2] for step in self._pending]
        for row in range(count):
            obs, action, _ = self._pending.popleft()
            window = rewards[row:]
            cols["obs"][row], cols["action"][row] = obs, action
            cols["reward"][row] = _discounted_sum(window, self.gamma)
            cols["next_obs"][row] = self._next_obs
            cols["done"][row] = float(done)
            cols["discount"][row] = self.gamma ** len(window)
        return cols


def nstep_episode(
    obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool, n: int, gamma: float
) -> dict[str, np.ndarray]:
    """n-step transitions of one whole episode (obs [T+1, d], actions [T, a], rewards [T]).

    Gives the same rows as NStepAccumulator fed the episode step by step; used for demonstrations so they
    are treated exactly like agent data (see FACTS.md: the authors' demos were 1-step).
    """
    _check_nstep(n, gamma)
    obs = np.asarray(obs, dtype=np.float32)
    actions = np.asarray(actions, dtype=np.float32)
    rewards = np.asarray(rewards, dtype=np.float64)
    steps = rewards.shape[0] if rewards.ndim == 1 else -1
    if (
        steps < 0
        or obs.ndim != 2
        or obs.shape[0] != steps + 1
        or actions.ndim != 2
        or actions.shape[0] != steps
    ):
        raise ValueError(
            f"episode: expected obs [T+1, d], actions [T, a], rewards [T]; got obs {obs.shape}, "
            f"actions {actions.shape}, rewards {rewards.shape}"
        )
    cols = empty_columns(obs.shape[1], actions.shape[1], steps)
    reward_list = rewards.tolist()
    for t in range(steps):
        m = min(n, steps - t)
        cols["reward"][t] = _discounted_sum(reward_list[t : t + m], float(gamma))
        cols["next_obs"][t] = obs[t + m]
        cols["done"][t] = float(bool(terminated) and t + m == steps)
        cols["discount"][t] = float(gamma) ** m
    cols["obs"][:] = obs[:steps]
    cols["action"][:] = actions
    return cols
