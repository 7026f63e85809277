"""Scripted demonstrator for peg-in-hole: turn to the nearest goal yaw, centre over the hole, insert.

It uses only the observation (the goal is the task-frame origin, the hole's mouth ``hole_depth`` above it)
and the env's velocity scales; ``shared.envs.demonstrators.HumanLike`` adds the human-like action noise
and pauses of the shipped demos.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from shared.envs.peg_in_hole import PegInHoleEnv
from shared.envs.quat import rotation_to_nearest

GOAL_YAWS = tuple(k * 0.5 * math.pi for k in range(4))  # the square peg's 90-degree symmetry


def nearest_goal_rotation(q) -> tuple[float, float, float]:
    """Rotation vector (task frame) from orientation q to the nearest of the four goal orientations."""
    return rotation_to_nearest(q, GOAL_YAWS)


class ScriptedPegInHole:
    """Proportional controller: hover above the mouth while aligning, then descend along the axis.

    ``xy_tol`` (m) and ``ang_tol`` (rad) decide when the peg is aligned enough to descend; ``hover`` (m)
    is the tip's height above the mouth while aligning; ``gain`` scales the proportional action (1 closes
    the error in one decision).
    """

    def __init__(
        self,
        env: gym.Env,
        xy_tol: float = 0.0003,
        ang_tol: float = 0.005,
        hover: float = 0.004,
        gain: float = 0.8,
    ) -> None:
        base = env.unwrapped
        if not isinstance(base, PegInHoleEnv):
            raise TypeError(f"ScriptedPegInHole needs a PegInHoleEnv, got {type(base).__name__}")
        self.env = base
        self.xy_tol, self.ang_tol = float(xy_tol), float(ang_tol)
        self.hover, self.gain = float(hover), float(gain)
        self.aligned = False

    def reset(self) -> None:
        self.aligned = False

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
        return np.clip(act, -1.0, 1.0).astype(np.float32)
