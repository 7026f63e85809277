"""`BulletTask`: what der's PyBullet assembly tasks (peg-in-hole, lap joint) share as one base class.

The parameters every task takes (control preset, physics step, forces, leash, reward, domain
randomisation, rendering) and their checks; the observation (pose and force/torque in the task frame,
clipped to the workspace and force bounds) and action spaces; the step's ending (safety stop, reward -d
+ R on success, termination, info); rendering and closing the task's own PyBullet client. A task adds its
scene, its reset and step physics, its distance to the goal and its camera.
"""

from __future__ import annotations

import abc
import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.envs.bullet import (
    disconnect,
    observation,
    resolve_preset,
    rgb_frame,
    safety_stop_reward,
    step_info,
)
from shared.envs.randomization import DomainRandomization


class BulletTask(gym.Env, abc.ABC):
    """Base of the PyBullet tasks. A subclass calls `_setup_task` then `_set_spaces` in its __init__, and
    defines `_distance(pos, orn)` and `_camera()`; its step ends with `_finish_step`."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def _setup_task(
        self,
        presets: dict[str, dict[str, Any]],
        preset: str,
        *,
        sim_steps_per_action: int | None,
        max_episode_steps: int | None,
        max_vel: float | None,
        max_rad: float | None,
        time_step: float,
        solver_iterations: int,
        max_force: float,
        safety_force: float,
        leash_pos: float,
        leash_rad: float,
        friction: float,
        success_reward: float,
        success_eps: float,
        orientation_weight: float,
        domain_randomization: bool,
        ft_noise: tuple[float, float] | None,
        ft_bias: tuple[float, float] | None,
        pose_noise: tuple[float, float] | None,
        friction_jitter: float | None,
        render_mode: str | None,
        render_size: tuple[int, int],
        positive: dict[str, float],
    ) -> None:
        """The shared parameters, checked and set; `positive` names the task's own that must be > 0."""
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        cfg = resolve_preset(
            presets, preset, sim_steps_per_action=sim_steps_per_action, max_episode_steps=max_episode_steps,
            max_vel=max_vel, max_rad=max_rad,
        )  # fmt: skip
        self.preset = preset
        self.sim_steps_per_action = cfg["sim_steps_per_action"]
        self.max_episode_steps = cfg["max_episode_steps"]
        self.max_vel = cfg["max_vel"]
        self.max_rad = cfg["max_rad"]
        common = {"max_vel": self.max_vel, "max_rad": self.max_rad, "time_step": time_step}
        last = {"max_force": max_force, "safety_force": safety_force, "success_eps": success_eps}
        for name, value in {**common, **positive, **last}.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self.time_step = float(time_step)
        self.solver_iterations = int(solver_iterations)
        self.max_force = float(max_force)
        self.safety_force = float(safety_force)
        self.leash_pos = float(leash_pos)
        self.leash_rad = float(leash_rad)
        self.friction = float(friction)
        self.success_reward = float(success_reward)
        self.success_eps = float(success_eps)
        self.orientation_weight = float(orientation_weight)
        self.dr = DomainRandomization(domain_randomization, ft_noise, ft_bias, pose_noise, friction_jitter)
        self.render_mode = render_mode
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self._ft = [0.0] * 6
        self._steps = 0

    def _set_spaces(self, pos_bounds: tuple, torque_arm: float) -> None:
        """Observation [pos 3, rotvec 3, angle 1, force 3, torque 3] within `pos_bounds` ((lo, hi) per
        axis) and forces up to ten times the larger force limit (torques that times `torque_arm`); the
        action is 6-D in [-1, 1] (linear and angular velocity of the leashed target)."""
        self.pos_bounds = tuple((float(lo), float(hi)) for lo, hi in pos_bounds)
        self.obs_force = 10.0 * max(self.max_force, self.safety_force)
        self.obs_torque = self.obs_force * torque_arm
        (xlo, xhi), (ylo, yhi), (zlo, zhi) = self.pos_bounds
        f, t = self.obs_force, self.obs_torque
        low = np.array([xlo, ylo, zlo, -1, -1, -1, 0, -f, -f, -f, -t, -t, -t], dtype=np.float32)
        high = np.array([xhi, yhi, zhi, 1, 1, 1, 1, f, f, f, t, t, t], dtype=np.float32)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(6,), dtype=np.float32)

    # ------------------------------------------------------------------ what a task defines
    @abc.abstractmethod
    def _distance(self, pos, orn) -> float:
        """The distance to the goal that the reward and success use (position plus weighted angle)."""

    @abc.abstractmethod
    def _camera(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(eye, target) of the rendering camera, world frame."""

    # ------------------------------------------------------------------ shared
    def _bounds(self) -> tuple:
        return self.pos_bounds

    def _obs(self, pos, orn) -> np.ndarray:
        pos, orn, ft = self.dr.observe(self.np_random, pos, orn, self._ft)
        return observation(pos, orn, ft, self._bounds(), self.obs_force, self.obs_torque)

    def _info(self, d: float, success: bool, contact_force: float, safety: bool) -> dict[str, Any]:
        return step_info(d, success, contact_force, safety)

    def _finish_step(self, pos, orn, contact_force: float):
        """The step's ending: a safety stop (contact force over `safety_force`) terminates with
        safety_stop_reward (the rest of the episode's -d charged at once); otherwise reward -d, plus
        `success_reward` and termination once d <= success_eps; truncation at max_episode_steps."""
        safety = contact_force > self.safety_force
        self._steps += 1
        d = self._distance(pos, orn)
        success = (not safety) and d <= self.success_eps
        reward = -d + (self.success_reward if success else 0.0)
        if safety:
            reward = safety_stop_reward(d, self._steps, self.max_episode_steps)
        terminated = success or safety
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        return (
            self._obs(pos, orn),
            float(reward),
            terminated,
            truncated,
            self._info(d, success, contact_force, safety),
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        eye, target = self._camera()
        return rgb_frame(self._cid, self.render_size, eye, target)

    def close(self) -> None:
        self._cid = disconnect(getattr(self, "_cid", -1))
        super().close()
