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

    task = resolve_env_id(cfg.env.id)
    if cfg.demos.source == "scripted":
        from shared.envs.demonstrators import generate

        demos = generate(task, cfg.demos.count, cfg.demos.seed, env_kwargs=dict(cfg.env.kwargs))
    elif cfg.demos.source == "files":
        demos = _demos_from_files(cfg, task)
    else:  # pragma: no cover - the config's Literal rules this out
        raise ValueError(f"demos.source {cfg.demos.source!r} is not supported")
    return [d.episode() for d in demos]


def _demos_from_files(cfg: RunConfig, task: str) -> list:
    """The first demos.count files in demos.path recorded on this run's task and preset (name order)."""
    from shared.demos import DemoError, load_dir

    preset = cfg.env.kwargs.get("preset")
    if preset is None:
        from shared.envs import make_env

        env = make_env(cfg.env.id, **cfg.env.kwargs)
        preset = getattr(env.unwrapped, "preset", None)
        env.close()
    every = load_dir(_demo_dir(cfg.demos.path))
    demos = [d for d in every if d.task == task and d.env_kwargs.get("preset") == preset]
    if len(demos) < cfg.demos.count:
        raise DemoError(
            str(cfg.demos.path), "demos.count",
            f"{cfg.demos.count} demos of {task} preset {preset!r} needed, the directory holds {len(demos)} "
            f"(of {len(every)} files)",
        )  # fmt: skip
    demos = demos[: cfg.demos.count]
    obs_dim, act_dim, _ = env_dims(cfg.env)
    for d in demos:
        if d.obs.shape[1] != obs_dim or d.action.shape[1] != act_dim:
            raise DemoError(
                f"{cfg.demos.path} (seed {d.seed})", "obs/action",
                f"dims {d.obs.shape[1]}/{d.action.shape[1]}, the env has {obs_dim}/{act_dim}",
            )  # fmt: skip
    return demos


def _demo_dir(path: str | None):
    """demos.path as given (relative to the working directory), else relative to der's source tree."""
    from pathlib import Path

    p = Path(str(path))
    if p.is_dir() or p.is_absolute():
        return p
    shipped = Path(__file__).resolve().parents[1] / p
    return shipped if shipped.is_dir() else p
