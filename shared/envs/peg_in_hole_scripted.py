"""Scripted demonstrator for peg-in-hole: turn to the nearest goal yaw, centre over the hole, insert.

It uses only the observation (the goal is the task-frame origin, the hole's mouth ``hole_depth`` above it)
and the env's velocity scales; optional Gaussian action noise and short pauses (seeded) make its episodes
differ the way a human's would.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from shared.envs.lap_joint import _quat_mul, _quat_rotvec, yaw_quat
from shared.envs.peg_in_hole import PegInHoleEnv


def nearest_goal_rotation(q) -> tuple[float, float, float]:
    """Rotation vector (task frame) from orientation q to the nearest of the four goal orientations."""
    best = None
    conj = (-q[0], -q[1], -q[2], q[3])
    for k in range(4):
        rv = _quat_rotvec(_quat_mul(yaw_quat(k * 0.5 * math.pi), conj))
        n2 = rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2
        if best is None or n2 < best[0]:
            best = (n2, rv)
    return best[1]


class ScriptedPegInHole:
    """Proportional controller: hover above the mouth while aligning, then descend along the axis.

    ``xy_tol`` (m) and ``ang_tol`` (rad) decide when the peg is aligned enough to descend; ``hover`` (m)
    is the tip's height above the mouth while aligning; ``gain`` scales the proportional action (1 closes
    the error in one decision). ``noise_std`` adds N(0, std) to every action component and ``pause_prob``
    holds still for up to ``max_pause`` decisions, both from ``seed``.
    """

    def __init__(
        self,
        env: gym.Env,
        xy_tol: float = 0.0003,
        ang_tol: float = 0.005,
        hover: float = 0.004,
        gain: float = 0.8,
        noise_std: float = 0.0,
        pause_prob: float = 0.0,
        max_pause: int = 3,
        seed: int | list[int] | None = None,
    ) -> None:
        base = env.unwrapped
        if not isinstance(base, PegInHoleEnv):
            raise TypeError(f"ScriptedPegInHole needs a PegInHoleEnv, got {type(base).__name__}")
        if noise_std < 0 or not 0 <= pause_prob <= 1 or max_pause < 1:
            raise ValueError("noise_std must be >= 0, pause_prob in [0, 1], max_pause >= 1")
        self.env = base
        self.xy_tol, self.ang_tol = float(xy_tol), float(ang_tol)
        self.hover, self.gain = float(hover), float(gain)
        self.noise_std, self.pause_prob, self.max_pause = float(noise_std), float(pause_prob), int(max_pause)
        self.rng = np.random.default_rng(seed)
        self.aligned = False
        self._pause_left = 0

    def reset(self) -> None:
        self.aligned = False
        self._pause_left = 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        env = self.env
        decision = env.time_step * env.sim_steps_per_action
        lin_step, ang_step = env.max_vel * decision, env.max_rad * decision
        x, y, z = (float(v) for v in obs[:3])
        rv = nearest_goal_rotation(tuple(float(v) for v in obs[3:7]))
        xy_err = math.hypot(x, y)
        ang_err = math.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
        mouth = env.hole_depth
        if xy_err <= self.xy_tol and ang_err <= self.ang_tol:
            self.aligned = True
        elif z > mouth and (xy_err > 3.0 * self.xy_tol or ang_err > 3.0 * self.ang_tol):
            self.aligned = False  # above the mouth a drift aborts the descent; inside, keep going
        target_z = -0.002 if self.aligned else mouth + self.hover
        k = self.gain
        act = np.array(
            [-k * x / lin_step, -k * y / lin_step, k * (target_z - z) / lin_step,
             k * rv[0] / ang_step, k * rv[1] / ang_step, k * rv[2] / ang_step],
            dtype=np.float64,
        )  # fmt: skip
        if self.pause_prob > 0.0:
            if self._pause_left > 0:
                self._pause_left -= 1
                return np.zeros(6, dtype=np.float32)
            if self.rng.random() < self.pause_prob:
                self._pause_left = int(self.rng.integers(0, self.max_pause))
                return np.zeros(6, dtype=np.float32)
        if self.noise_std > 0.0:
            act = act + self.rng.normal(0.0, self.noise_std, size=6)
        return np.clip(act, -1.0, 1.0).astype(np.float32)
