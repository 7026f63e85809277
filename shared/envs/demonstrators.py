"""Scripted demonstrations for every der task, recorded as ``shared.demos.files.Demo`` episodes.

``scripted_policy(env, ...)`` picks the task's privileged controller (point-insertion, peg-in-hole,
lap-joint) with human-like Gaussian action noise and short pauses; ``record(env, policy, seed)`` rolls one
episode out into a Demo; ``generate(task, count, seed)`` keeps the successful ones.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from shared.demos.files import Demo
from shared.envs import LAP_JOINT_ID, PEG_IN_HOLE_ID, POINT_INSERTION_ID, make_env, resolve_env_id
from shared.envs.success import SuccessRule

Policy = Callable[[np.ndarray], np.ndarray]


class HumanLike:
    """Wrap a controller with N(0, noise_std) action noise and pauses of up to ``max_pause`` decisions."""

    def __init__(self, policy: Policy, noise_std: float, pause_prob: float, max_pause: int = 3,
                 seed: Any = None) -> None:  # fmt: skip
        if noise_std < 0 or not 0 <= pause_prob <= 1 or max_pause < 1:
            raise ValueError("noise_std must be >= 0, pause_prob in [0, 1], max_pause >= 1")
        self.policy, self.noise_std, self.pause_prob, self.max_pause = (
            policy,
            noise_std,
            pause_prob,
            max_pause,
        )
        self.rng = np.random.default_rng(seed)
        self._pause_left = 0

    def reset(self) -> None:
        self._pause_left = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        act = np.asarray(self.policy(obs), dtype=np.float64)
        if self.pause_prob > 0:
            if self._pause_left > 0:
                self._pause_left -= 1
                return np.zeros_like(act, dtype=np.float32)
            if self.rng.random() < self.pause_prob:
                self._pause_left = int(self.rng.integers(0, self.max_pause))
                return np.zeros_like(act, dtype=np.float32)
        if self.noise_std > 0:
            act = act + self.rng.normal(0.0, self.noise_std, size=act.shape)
        return np.clip(act, -1.0, 1.0).astype(np.float32)


def scripted_policy(
    env: gym.Env, noise_std: float = 0.1, pause_prob: float = 0.05, seed: Any = None
) -> Policy:
    """The task's scripted demonstrator for ``env`` (a der task), with human-like noise and pauses."""
    base = env.unwrapped
    from shared.envs.lap_joint import LapJointEnv
    from shared.envs.point_insertion import PointInsertionEnv

    if isinstance(base, PointInsertionEnv):
        from shared.envs.scripted import ScriptedInsertion

        ctrl = ScriptedInsertion.for_env(env, noise_std=noise_std, pause_prob=pause_prob, seed=seed)

        class _Act:
            reset = ctrl.reset

            def __call__(self, obs: np.ndarray) -> np.ndarray:
                return ctrl.act(obs)

        return _Act()
    if isinstance(base, LapJointEnv):
        from shared.envs.lap_joint_scripted import ScriptedLapJoint

        return HumanLike(ScriptedLapJoint(env), noise_std, pause_prob, seed=seed)
    from shared.envs.peg_in_hole import PegInHoleEnv

    if isinstance(base, PegInHoleEnv):
        from shared.envs.peg_in_hole_scripted import ScriptedPegInHole

        return HumanLike(ScriptedPegInHole(env), noise_std, pause_prob, seed=seed)
    raise ValueError(
        f"no scripted demonstrator for {type(base).__name__}; der has them for "
        f"{POINT_INSERTION_ID}, {PEG_IN_HOLE_ID} and {LAP_JOINT_ID}"
    )


def checked_action(action: Any, space: gym.spaces.Box) -> np.ndarray:
    """A policy's action as float32 of the action space's shape, clipped to its bounds.

    ValueError when the shape is wrong or a value is NaN or infinite: a controller bug, not an action.
    """
    a = np.asarray(action, dtype=np.float64)
    if a.size != int(np.prod(space.shape)):
        raise ValueError(
            f"the policy returned an action of shape {a.shape}; the action space has shape {space.shape}"
        )
    a = a.reshape(space.shape)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"the policy returned a non-finite action {a.tolist()}")
    return np.clip(a, space.low, space.high).astype(np.float32)


def record(env: gym.Env, policy: Policy, seed: int, task: str, env_kwargs: dict[str, Any],
           source: str = "scripted", device: str = "script",
           rule: SuccessRule | None = None) -> Demo:  # fmt: skip
    """Roll out one episode of ``policy`` (obs -> action in the env's units) from ``env.reset(seed=seed)``.

    Success is decided by ``rule`` (default ``auto``: ``info["is_success"]`` when the env reports it, else
    terminated and not truncated). Actions are checked and clipped to the action space
    (``checked_action``); the clipped ones are recorded. A policy with ``reset()`` is reset first; one
    with ``observe(obs, reward, terminated, truncated, info)`` sees every step's outcome.
    """
    rule = rule if rule is not None else SuccessRule("auto")
    rule.reset()
    obs, info = env.reset(seed=seed)
    if hasattr(policy, "reset"):
        policy.reset()
    observe = getattr(policy, "observe", None)
    obs_l, act_l, rew_l = [np.asarray(obs, np.float32)], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = checked_action(policy(obs), env.action_space)
        obs, reward, terminated, truncated, info = env.step(action)
        rule.update(reward, terminated, truncated, info)
        if observe is not None:
            observe(obs, reward, terminated, truncated, info)
        obs_l.append(np.asarray(obs, np.float32))
        act_l.append(action)
        rew_l.append(reward)
    return Demo(
        obs=np.stack(obs_l).astype(np.float32),
        action=np.stack(act_l).astype(np.float32),
        reward=np.asarray(rew_l, dtype=np.float32),
        task=resolve_env_id(task),
        env_kwargs=dict(env_kwargs),
        source=source,
        device=device,
        seed=int(seed),
        success=rule.success(),
        terminated=bool(terminated),
        truncated=bool(truncated),
        success_rule={"mode": rule.mode, "return_threshold": rule.return_threshold},
    )


def generate(task: str, count: int, seed: int, env_kwargs: dict[str, Any] | None = None,
             noise_std: float = 0.1, pause_prob: float = 0.05, max_attempts: int | None = None,
             progress: Callable[[int, int], None] | None = None) -> list[Demo]:  # fmt: skip
    """``count`` successful scripted demos of ``task`` (deterministic for ``seed``); failed tries skipped.

    RuntimeError when ``max_attempts`` (default 10 * count) run out first.
    """
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    kwargs = dict(env_kwargs or {})
    env = make_env(task, **kwargs)
    seeds = np.random.default_rng(seed)
    limit = max_attempts if max_attempts is not None else 10 * max(count, 1)
    demos: list[Demo] = []
    try:
        for attempt in range(limit):
            if len(demos) >= count:
                break
            ep_seed = int(seeds.integers(0, 2**31 - 1))
            policy = scripted_policy(env, noise_std, pause_prob, seed=[int(seed) & 0xFFFFFFFF, attempt])
            demo = record(env, policy, ep_seed, task, kwargs)
            if demo.success:
                demos.append(demo)
                if progress is not None:
                    progress(len(demos), count)
    finally:
        env.close()
    if len(demos) < count:
        raise RuntimeError(
            f"only {len(demos)} of {count} scripted demos of {task} succeeded in {limit} attempts"
        )
    return demos
