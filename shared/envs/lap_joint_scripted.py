"""Scripted (privileged) demonstrator for lap-joint: align yaw, centre over the notch, descend.

It reads the randomised ground timber pose (``goal_pos``, ``goal_yaw``) from ``env.unwrapped``, which a
learning policy cannot see; it is meant for demos and as a sanity check that the task is solvable.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from shared.envs.lap_joint import LapJointEnv
from shared.envs.quat import rotation_to_nearest


class ScriptedLapJoint:
    """Proportional controller: hover (legs clear of the ground timber) while aligning, then descend.

    ``xy_tol`` (m) and ``yaw_tol`` (rad) decide when the piece is aligned enough to descend;
    ``hover_margin`` (m) is the clearance of the held piece's legs above the ground timber's top while
    aligning; ``gain`` scales the proportional action (1 = close the error in one decision).
    """

    def __init__(
        self,
        env: gym.Env,
        xy_tol: float = 0.0003,
        yaw_tol: float = 0.004,
        hover_margin: float = 0.003,
        gain: float = 0.8,
    ) -> None:
        base = env.unwrapped
        if not isinstance(base, LapJointEnv):
            raise TypeError(f"ScriptedLapJoint needs a LapJointEnv, got {type(base).__name__}")
        self.env = base
        self.xy_tol = float(xy_tol)
        self.yaw_tol = float(yaw_tol)
        self.hover_z = 2.0 * base.depth + float(hover_margin)
        self.gain = float(gain)
        self.aligned = False

    def reset(self) -> None:
        self.aligned = False

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        env = self.env
        decision = env.time_step * env.sim_steps_per_action
        lin_step = env.max_vel * decision
        ang_step = env.max_rad * decision
        gx, gy, gz = env.goal_pos
        x, y, z = (float(v) for v in obs[:3])
        q = tuple(float(v) for v in obs[3:7])
        ex, ey = gx - x, gy - y
        # Rotation from the current orientation to the goal (nearer of the two symmetric goals).
        rv = rotation_to_nearest(q, (env.goal_yaw, env.goal_yaw + math.pi))
        xy_err = math.hypot(ex, ey)
        ang_err = math.sqrt(rv[0] ** 2 + rv[1] ** 2 + rv[2] ** 2)
        if xy_err <= self.xy_tol and ang_err <= self.yaw_tol:
            self.aligned = True
        elif xy_err > 3.0 * self.xy_tol or ang_err > 3.0 * self.yaw_tol:
            self.aligned = False
        # Aligned: descend (aiming 2 mm below the goal); otherwise hover with the legs clear of the ground.
        target_z = gz - 0.002 if self.aligned else gz + self.hover_z
        k = self.gain
        a = np.array(
            [
                k * ex / lin_step,
                k * ey / lin_step,
                k * (target_z - z) / lin_step,
                k * rv[0] / ang_step,
                k * rv[1] / ang_step,
                k * rv[2] / ang_step,
            ],
            dtype=np.float64,
        )
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def run_episode(env: gym.Env, seed: int, policy: ScriptedLapJoint | None = None) -> dict:
    """One scripted episode; returns {"success", "steps", "return", "safety_stop"}."""
    policy = policy or ScriptedLapJoint(env)
    policy.reset()
    obs, _ = env.reset(seed=seed)
    ret, steps, info = 0.0, 0, {}
    while True:
        obs, r, term, trunc, info = env.step(policy(obs))
        ret += r
        steps += 1
        if term or trunc:
            break
    return {
        "success": bool(info.get("is_success")),
        "steps": steps,
        "return": ret,
        "safety_stop": bool(info.get("safety_stop")),
    }
