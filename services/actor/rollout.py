"""Worker-side pure pieces: Ape-X noise schedule, OU noise, n-step returns and fixed-size fragments."""

from __future__ import annotations

from collections import deque

import numpy as np

from shared.transitions import PackedColumns, empty_columns, num_rows, pack_columns


def per_worker_noise_scale(base_scale: float, worker_index: int, num_workers: int) -> float:
    """Ape-X exploration schedule: base_scale * 0.4 ** (1 + 7 i / (N - 1)); base_scale * 0.4 when N == 1."""
    if num_workers < 1:
        raise ValueError(f"num_workers: expected >= 1, got {num_workers}")
    if not 0 <= worker_index < num_workers:
        raise ValueError(f"worker_index: expected 0 <= i < {num_workers}, got {worker_index}")
    if num_workers == 1:
        return float(base_scale) * 0.4
    return float(base_scale) * 0.4 ** (1.0 + 7.0 * worker_index / (num_workers - 1))


class OUNoise:
    """Ornstein-Uhlenbeck noise x += theta * (-x) + sigma * N(0, 1); sample() returns scale * x."""

    def __init__(
        self,
        act_dim: int,
        theta: float = 0.15,
        sigma: float = 0.2,
        scale: float = 0.1,
        rng: np.random.Generator | None = None,
    ) -> None:
        if act_dim < 1:
            raise ValueError(f"act_dim: expected >= 1, got {act_dim}")
        for name, value in (("theta", theta), ("sigma", sigma), ("scale", scale)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")
        self.act_dim, self.theta, self.sigma, self.scale = (
            int(act_dim),
            float(theta),
            float(sigma),
            float(scale),
        )
        self.rng = rng if rng is not None else np.random.default_rng()
        self.state = np.zeros(self.act_dim)

    def reset(self) -> None:
        """Back to zero, e.g. at the start of an episode."""
        self.state = np.zeros(self.act_dim)

    def sample(self) -> np.ndarray:
        """Advance one step and return the scaled noise as float32 [act_dim]."""
        self.state = (
            self.state - self.theta * self.state + self.sigma * self.rng.standard_normal(self.act_dim)
        )
        return (self.scale * self.state).astype(np.float32)


class GaussianNoise:
    """Independent N(0, scale^2) noise per step (the alternative to OU; no state to reset)."""

    def __init__(self, act_dim: int, scale: float = 0.1, rng: np.random.Generator | None = None) -> None:
        if act_dim < 1:
            raise ValueError(f"act_dim: expected >= 1, got {act_dim}")
        if not (np.isfinite(scale) and scale >= 0):
            raise ValueError(f"scale: expected a finite value >= 0, got {scale}")
        self.act_dim, self.scale = int(act_dim), float(scale)
        self.rng = rng if rng is not None else np.random.default_rng()

    def reset(self) -> None:
        """Nothing to reset (kept for the OUNoise interface)."""

    def sample(self) -> np.ndarray:
        return (self.scale * self.rng.standard_normal(self.act_dim)).astype(np.float32)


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


class FragmentBuffer:
    """Collects transition rows and hands them out in fragments of exactly size rows, as packed rows
    (shared.transitions.PackedColumns: what goes on the wire, so a fragment is encoded without a copy)."""

    def __init__(self, size: int) -> None:
        if int(size) != size or size < 1:
            raise ValueError(f"size: expected an integer >= 1, got {size}")
        self.size = int(size)
        self._parts: list[np.ndarray] = []
        self._rows = 0
        self._obs_dim = 0

    @property
    def pending_rows(self) -> int:
        return self._rows

    def add(self, columns: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        """Add rows; returns the full fragments now ready (possibly none)."""
        rows = num_rows(columns)
        if rows == 0:
            return []
        # Packed into a new block: a caller reusing its arrays cannot change rows already queued.
        packed = pack_columns({k: np.asarray(v, dtype=np.float32) for k, v in columns.items()})
        self._parts.append(packed.block)
        self._obs_dim = packed.obs_dim
        self._rows += rows
        if self._rows < self.size:
            return []
        merged = np.concatenate(self._parts) if len(self._parts) > 1 else self._parts[0]
        full = self._rows // self.size * self.size
        fragments = [
            PackedColumns(merged[i : i + self.size], self._obs_dim) for i in range(0, full, self.size)
        ]
        rest = merged[full:]
        self._parts, self._rows = ([rest] if len(rest) else []), len(rest)
        return fragments

    def flush(self) -> dict[str, np.ndarray] | None:
        """The remaining rows (fewer than size), or None when empty."""
        if not self._parts:
            return None
        rest = np.concatenate(self._parts) if len(self._parts) > 1 else self._parts[0]
        self._parts, self._rows = [], 0
        return PackedColumns(rest, self._obs_dim)
