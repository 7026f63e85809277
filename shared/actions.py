"""The policy's action units and the env's: der's actors output [-1, 1] (tanh); envs take [low, high].

Replay shards, the pool and the learner hold actions in the policy's units, [-1, 1] per dimension, so
one network serves every env. Workers map an action to the env's units right before ``env.step``;
demo files keep the env's own units (what a controller or a person sent) and are mapped back when they
are preloaded. For der's own tasks the two are the same ([-1, 1]) and the mapping is the identity.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces


class ActionScaler:
    """Affine map between [-1, 1] and a bounded Box's [low, high], per dimension."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        low = np.asarray(low, dtype=np.float64).reshape(-1)
        high = np.asarray(high, dtype=np.float64).reshape(-1)
        if low.shape != high.shape:
            raise ValueError(f"action bounds have shapes {low.shape} and {high.shape}")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError(
                f"the action space must be bounded (finite low and high) for der's tanh policy; "
                f"got low={low.tolist()} high={high.tolist()}"
            )
        if np.any(high <= low):
            raise ValueError(f"action bounds need high > low in every dimension; got {low}, {high}")
        self.low, self.high = low, high
        self.identity = bool(np.all(low == -1.0) and np.all(high == 1.0))

    @classmethod
    def for_space(cls, space: spaces.Space) -> ActionScaler:
        if not isinstance(space, spaces.Box):
            raise ValueError(f"der needs a gymnasium.spaces.Box action space, got {space}")
        return cls(space.low, space.high)

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    def to_env(self, action: np.ndarray) -> np.ndarray:
        """Policy units [-1, 1] -> the env's [low, high] (float32, clipped to the bounds)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        if self.identity:
            return a.astype(np.float32)
        return np.clip(self.low + (a + 1.0) * 0.5 * (self.high - self.low), self.low, self.high).astype(
            np.float32
        )

    def from_env(self, action: np.ndarray) -> np.ndarray:
        """The env's units -> policy units [-1, 1] (float32; values outside the bounds are clipped)."""
        x = np.asarray(action, dtype=np.float64)
        if not self.identity:
            x = 2.0 * (x - self.low) / (self.high - self.low) - 1.0
        return np.clip(x, -1.0, 1.0).astype(np.float32)

    def clip(self, action: np.ndarray) -> np.ndarray:
        """An action in the env's units, clipped to the bounds (float32)."""
        return np.clip(np.asarray(action, dtype=np.float64), self.low, self.high).astype(np.float32)
