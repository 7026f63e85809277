"""What every service derives from the env config: dims and limits (RunSpec), and the demo episodes."""

from __future__ import annotations

import functools
import json
import math

import numpy as np

from shared.config import EnvConfig, RunConfig
from shared.messages import RunSpec


@functools.lru_cache(maxsize=16)
def _env_dims(env_id: str, kwargs_json: str) -> tuple[int, int, int]:
    from shared.envs import make_env

    env = make_env(env_id, **json.loads(kwargs_json))
    try:
        obs_dim = int(np.prod(env.observation_space.shape))
        act_dim = int(np.prod(env.action_space.shape))
        max_steps = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 0
        max_steps = max_steps or int(getattr(env.unwrapped, "max_episode_steps", 0) or 1000)
    finally:
        env.close()
    return obs_dim, act_dim, int(max_steps)


def env_dims(env: EnvConfig) -> tuple[int, int, int]:
    """(obs_dim, act_dim, max_episode_steps) of the configured env."""
    return _env_dims(env.id, json.dumps(env.kwargs, sort_keys=True))


def run_spec(cfg: RunConfig) -> RunSpec:
    obs_dim, act_dim, max_steps = env_dims(cfg.env)
    return RunSpec(
        obs_dim=obs_dim,
        act_dim=act_dim,
        max_fragment_rows=max(cfg.actor.sample_batch_size, 1) * 4,
        max_episode_steps=max_steps,
        max_sample_batch=max(cfg.learner.train_batch_size, 1) * 4,
    )


def demo_capacity(cfg: RunConfig) -> int:
    """Zone size C: demo_fraction of a shard, at least one whole episode (issue 2)."""
    _, _, max_steps = env_dims(cfg.env)
    return max(math.ceil(cfg.replay.demo_fraction * cfg.replay.shard_capacity), max_steps)


def human_demos(cfg: RunConfig) -> list[dict[str, np.ndarray]]:
    """The run's human demonstrations as raw episodes (obs, action, reward, terminated)."""
    from shared.envs import resolve_env_id

    if cfg.demos.source == "scripted":
        if resolve_env_id(cfg.env.id) != "der/PointInsertion-v0":
            raise ValueError(
                f"demos.source 'scripted' has a controller only for point-insertion, not {cfg.env.id!r}"
            )
        from shared.envs.scripted import generate_demos

        return generate_demos(cfg.demos.count, cfg.demos.seed, env_kwargs=dict(cfg.env.kwargs))
    raise ValueError(f"demos.source {cfg.demos.source!r} is not supported")
