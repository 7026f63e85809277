"""What every service derives from the env config: dims and limits (RunSpec), and the demo episodes."""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

import numpy as np

from shared.actions import ActionScaler
from shared.config import EnvConfig, RunConfig
from shared.protocol.messages import RunSpec


@dataclass(frozen=True)
class EnvInfo:
    """What the services need to know of an env: dims, episode limit, action bounds, preset."""

    gym_id: str
    obs_dim: int
    act_dim: int
    max_episode_steps: int
    act_low: tuple[float, ...]
    act_high: tuple[float, ...]
    preset: str | None

    @property
    def actions(self) -> ActionScaler:
        """Policy units [-1, 1] <-> the env's action units (shared/actions.py)."""
        return ActionScaler(np.array(self.act_low), np.array(self.act_high))


@functools.lru_cache(maxsize=16)
def _env_info(env_id: str, kwargs_json: str) -> EnvInfo:
    from shared.envs import make_env, resolve_env_id

    env = make_env(env_id, **json.loads(kwargs_json))
    try:
        space = env.action_space
        max_steps = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 0
        max_steps = max_steps or int(getattr(env.unwrapped, "max_episode_steps", 0) or 1000)
        return EnvInfo(
            gym_id=resolve_env_id(env_id),
            obs_dim=int(np.prod(env.observation_space.shape)),
            act_dim=int(np.prod(space.shape)),
            max_episode_steps=int(max_steps),
            act_low=tuple(float(v) for v in np.asarray(space.low, np.float64).reshape(-1)),
            act_high=tuple(float(v) for v in np.asarray(space.high, np.float64).reshape(-1)),
            preset=getattr(env.unwrapped, "preset", None),
        )
    finally:
        env.close()


def env_info(env: EnvConfig) -> EnvInfo:
    """Made once per process and env config (the env is closed again at once)."""
    return _env_info(env.id, json.dumps(env.kwargs, sort_keys=True))


def env_dims(env: EnvConfig) -> tuple[int, int, int]:
    """(obs_dim, act_dim, max_episode_steps) of the configured env."""
    info = env_info(env)
    return info.obs_dim, info.act_dim, info.max_episode_steps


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
    """The least zone size C0: demo_fraction of a shard, at least one whole episode (issue 2); a shard's zone
    grows past it to hold its human demos and one episode more (services/replay/buffer.py: zone_plan)."""
    _, _, max_steps = env_dims(cfg.env)
    return max(math.ceil(cfg.replay.demo_fraction * cfg.replay.shard_capacity), max_steps)


def human_demos(cfg: RunConfig) -> list[dict[str, np.ndarray]]:
    """The run's human demonstrations as raw episodes (obs, action, reward, terminated), actions in the
    policy's units [-1, 1] like every other transition (shared/actions.py)."""
    info = env_info(cfg.env)
    if cfg.demos.source == "scripted":
        from shared.envs.demonstrators import generate

        demos = generate(info.gym_id, cfg.demos.count, cfg.demos.seed, env_kwargs=dict(cfg.env.kwargs))
    elif cfg.demos.source == "files":
        demos = demos_from_files(cfg)
    else:  # pragma: no cover - the config's Literal rules this out
        raise ValueError(f"demos.source {cfg.demos.source!r} is not supported")
    scaler = info.actions
    return [{**d.episode(), "action": scaler.from_env(d.action)} for d in demos]


def matching_demos(cfg: RunConfig) -> tuple[list, int]:
    """The demos in demos.path recorded on this run's task and preset (name order), and how many demo
    files the directory holds in all; DemoError for a missing directory or a bad file."""
    from shared.demos.files import load_dir

    info = env_info(cfg.env)
    preset = cfg.env.kwargs.get("preset", info.preset)
    every = load_dir(demo_dir(cfg.demos.path))
    return [d for d in every if d.task == info.gym_id and d.env_kwargs.get("preset") == preset], len(every)


def select_demos(cfg: RunConfig, found: list) -> list:
    """The first demos.count of the matching demos, checked against the env's dims."""
    from shared.demos.files import DemoError

    info = env_info(cfg.env)
    if len(found) < cfg.demos.count:
        raise DemoError(
            str(cfg.demos.path), "demos.count",
            f"{cfg.demos.count} demos of {info.gym_id} preset {info.preset!r} needed, the directory holds "
            f"{len(found)}",
        )  # fmt: skip
    demos = found[: cfg.demos.count]
    for d in demos:
        if d.obs.shape[1] != info.obs_dim or d.action.shape[1] != info.act_dim:
            raise DemoError(
                f"{cfg.demos.path} (seed {d.seed})", "obs/action",
                f"dims {d.obs.shape[1]}/{d.action.shape[1]}, the env has {info.obs_dim}/{info.act_dim}",
            )  # fmt: skip
    return demos


def demos_from_files(cfg: RunConfig) -> list:
    """The first demos.count files in demos.path recorded on this run's task and preset (name order)."""
    return select_demos(cfg, matching_demos(cfg)[0])


def demo_dir(path: str | None):
    """demos.path as given (relative to the working directory), else relative to der's source tree."""
    from pathlib import Path

    p = Path(str(path))
    if p.is_dir() or p.is_absolute():
        return p
    shipped = Path(__file__).resolve().parents[1] / p
    return shipped if shipped.is_dir() else p
