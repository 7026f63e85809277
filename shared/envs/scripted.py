"""A scripted controller for point-insertion, and demonstrations recorded with it.

The controller sees only the observation (it knows the goal pose, fixed at the task-frame origin, and the
hole's depth): it turns the peg to the nearest multiple of 90 deg in yaw and levels it, centres it above the
hole while hovering just above the surface, then presses it down. Optional Gaussian action noise and short
pauses (from a seeded rng) make demonstrations differ like a human's would.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.envs.point_insertion import PointInsertionEnv, quat_to_euler, wrap_quarter


def _clip1(v: float) -> float:
    return -1.0 if v < -1.0 else (1.0 if v > 1.0 else v)


class ScriptedInsertion:
    """Align yaw (mod 90 deg) and tilt, centre xy, then descend. ``act(obs) -> np.ndarray[6]`` in [-1, 1]."""

    def __init__(
        self,
        depth: float = 0.02,
        max_lin_vel: float = 0.02,
        max_ang_vel: float = 0.5,
        dt: float = 0.1,
        hover: float = 0.004,
        xy_tol: float = 0.0004,
        yaw_tol: float = 0.015,
        tilt_tol: float = 0.02,
        gain: float = 0.8,
        noise_std: float = 0.0,
        pause_prob: float = 0.0,
        max_pause: int = 3,
        seed: int | None = None,
    ) -> None:
        if noise_std < 0 or not 0 <= pause_prob <= 1 or max_pause < 1:
            raise ValueError("noise_std must be >= 0, pause_prob in [0, 1], max_pause >= 1")
        self.depth = float(depth)
        self.lin = float(max_lin_vel) * float(dt)
        self.ang = float(max_ang_vel) * float(dt)
        self.hover = float(hover)
        self.xy_tol = float(xy_tol)
        self.yaw_tol = float(yaw_tol)
        self.tilt_tol = float(tilt_tol)
        self.gain = float(gain)
        self.noise_std = float(noise_std)
        self.pause_prob = float(pause_prob)
        self.max_pause = int(max_pause)
        self.rng = np.random.default_rng(seed)
        self._pause_left = 0

    @classmethod
    def for_env(cls, env: Any, **kwargs) -> ScriptedInsertion:
        """A controller matched to a (possibly wrapped) PointInsertionEnv's geometry and velocity scales."""
        e = env.unwrapped
        return cls(depth=e.depth, max_lin_vel=e.max_lin_vel, max_ang_vel=e.max_ang_vel, dt=e.dt, **kwargs)

    def reset(self) -> None:
        self._pause_left = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64).tolist()
        x, y, z = o[0], o[1], o[2]
        roll, pitch, yaw = quat_to_euler(o[3], o[4], o[5], o[6])
        yaw_e = wrap_quarter(yaw)
        g = self.gain
        wx = _clip1(-g * roll / self.ang)
        wy = _clip1(-g * pitch / self.ang)
        wz = _clip1(-g * yaw_e / self.ang)
        ax = _clip1(-g * x / self.lin)
        ay = _clip1(-g * y / self.lin)
        surface = self.depth
        aligned = (
            abs(yaw_e) < self.yaw_tol
            and math.hypot(roll, pitch) < self.tilt_tol
            and abs(x) < self.xy_tol
            and abs(y) < self.xy_tol
        )
        # Press down once aligned (and keep pressing inside the hole); until then hover above the surface.
        az = -1.0 if aligned or z < surface else _clip1(g * (surface + self.hover - z) / self.lin)
        act = [ax, ay, az, wx, wy, wz]
        if self.pause_prob > 0.0:
            if self._pause_left > 0:
                self._pause_left -= 1
                return np.zeros(6, dtype=np.float32)
            if self.rng.random() < self.pause_prob:
                self._pause_left = int(self.rng.integers(0, self.max_pause))
                return np.zeros(6, dtype=np.float32)
        out = np.asarray(act, dtype=np.float64)
        if self.noise_std > 0.0:
            out = out + self.rng.normal(0.0, self.noise_std, size=6)
        return np.clip(out, -1.0, 1.0).astype(np.float32)


def rollout(env: Any, controller: ScriptedInsertion, seed: int) -> dict[str, Any]:
    """One episode of ``controller`` in ``env`` from ``reset(seed=seed)``, as raw arrays."""
    obs, info = env.reset(seed=seed)
    controller.reset()
    obs_l, act_l, rew_l = [obs], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action = controller.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        obs_l.append(obs)
        act_l.append(action)
        rew_l.append(reward)
    return {
        "obs": np.asarray(obs_l, dtype=np.float32),
        "action": np.asarray(act_l, dtype=np.float32).reshape(-1, 6),
        "reward": np.asarray(rew_l, dtype=np.float32),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "seed": int(seed),
        "success": bool(info.get("is_success", False)),
    }


def generate_demos(
    count: int,
    seed: int,
    env_kwargs: dict[str, Any] | None = None,
    noise_std: float = 0.1,
    pause_prob: float = 0.05,
    max_attempts: int | None = None,
) -> list[dict[str, Any]]:
    """Roll out ``count`` successful scripted episodes of point-insertion (deterministic for ``seed``).

    Each episode is a dict of raw arrays: obs [T+1, 13], action [T, 6], reward [T] (float32), and
    terminated, truncated, success (bool) and seed (the env's reset seed). Failed attempts are skipped and
    retried with the next episode seed; RuntimeError if ``max_attempts`` (default 10 * count) run out.
    """
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    env = PointInsertionEnv(**(env_kwargs or {}))
    seeds = np.random.default_rng(seed)
    limit = max_attempts if max_attempts is not None else 10 * max(count, 1)
    demos: list[dict[str, Any]] = []
    attempt = 0
    while len(demos) < count:
        if attempt >= limit:
            raise RuntimeError(f"only {len(demos)} of {count} scripted demos succeeded in {limit} attempts")
        ep_seed = int(seeds.integers(0, 2**31 - 1))
        controller = ScriptedInsertion.for_env(
            env, noise_std=noise_std, pause_prob=pause_prob, seed=[int(seed) & 0xFFFFFFFF, attempt]
        )
        demo = rollout(env, controller, ep_seed)
        attempt += 1
        if demo["success"]:
            demos.append(demo)
    env.close()
    return demos
