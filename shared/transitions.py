"""The transition columns every service agrees on; pure numpy, no transport."""

from __future__ import annotations

import numpy as np

# Where a stored transition came from (carried with every sample, see docs/protocol.md).
SOURCE_AGENT = 0
SOURCE_HUMAN = 1
SOURCE_POOL = 2
SOURCE_NAMES = {SOURCE_AGENT: "agent", SOURCE_HUMAN: "human_demo", SOURCE_POOL: "pool_demo"}

# n-step transitions: reward is the discounted n-step sum, discount is gamma**m for the m <= n steps
# actually taken, done is 1.0 when the episode terminated (not truncated) within those m steps.
COLUMNS = ("obs", "action", "reward", "next_obs", "done", "discount")


def column_shapes(obs_dim: int, act_dim: int) -> dict[str, tuple[int, ...]]:
    """Per-row shape of each column (the row axis is left out)."""
    return {
        "obs": (obs_dim,),
        "action": (act_dim,),
        "reward": (),
        "next_obs": (obs_dim,),
        "done": (),
        "discount": (),
    }


def empty_columns(obs_dim: int, act_dim: int, n: int = 0) -> dict[str, np.ndarray]:
    """Zero-filled float32 columns with n rows."""
    return {k: np.zeros((n, *s), dtype=np.float32) for k, s in column_shapes(obs_dim, act_dim).items()}


def concat_columns(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate column dicts row-wise."""
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in COLUMNS}


def num_rows(columns: dict[str, np.ndarray]) -> int:
    """Number of transitions held by a column dict."""
    return int(columns["reward"].shape[0])
