"""Valid messages for tests, built with their fields overridable one by one."""

from __future__ import annotations

from typing import Any

import numpy as np

from shared.protocol.messages import EpisodeRecord


def episode_record(steps: int = 10, obs_dim: int = 13, act_dim: int = 6, seed: int = 0, **over: Any) -> bytes:
    """An encoded successful EpisodeRecord of `steps` steps (random observations, actions in [-1, 1])."""
    rng = np.random.default_rng(seed)
    fields: dict[str, Any] = dict(
        sender="a.w0", incarnation="0123456789abcdef", seq=1, actor_id="a", worker=0, episode_id=1,
        policy_version=1, seed=seed, obs=rng.standard_normal((steps + 1, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32), reward=np.zeros(steps, np.float32),
        terminated=True, truncated=False, success=True,
    )  # fmt: skip
    fields.update(over)
    return EpisodeRecord(**fields).encode()
