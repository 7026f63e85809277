"""Pieces shared by der's PyBullet tasks: presets, the leashed target, observations, frames, info."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import pybullet as p

from shared.envs.quat import fix_sign, quat_angle, quat_mul

PRESET_KEYS = ("sim_steps_per_action", "max_episode_steps", "max_vel", "max_rad")


def resolve_preset(presets: dict[str, dict[str, Any]], preset: str, **overrides: Any) -> dict[str, Any]:
    """The preset's control settings with any explicit (non-None) overrides, validated."""
    if preset not in presets:
        raise ValueError(f"preset must be one of {sorted(presets)}, got {preset!r}")
    cfg = dict(presets[preset])
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    cfg["sim_steps_per_action"], cfg["max_episode_steps"] = (
        int(cfg["sim_steps_per_action"]), int(cfg["max_episode_steps"])
    )  # fmt: skip
    cfg["max_vel"], cfg["max_rad"] = float(cfg["max_vel"]), float(cfg["max_rad"])
    if cfg["sim_steps_per_action"] < 1 or cfg["max_episode_steps"] < 1:
        raise ValueError("sim_steps_per_action and max_episode_steps must be >= 1")
    return cfg


def check_action(action: Any) -> list[float]:
    """A 6-D action as floats, NaN as 0, clipped to [-1, 1]; ValueError for another length."""
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] != 6:
        raise ValueError(f"action must have 6 components, got shape {np.shape(action)}")
    # np.clip(np.nan_to_num(a), -1, 1) in plain floats: the same values at a tenth of the cost per step.
    return [(-1.0 if v < -1.0 else 1.0 if v > 1.0 else v) if v == v else 0.0 for v in a.tolist()]


def advance_target(target_pos: list[float], target_orn, pos, orn, step_lin: tuple[float, float, float],
                   dq, leash_pos: float, leash_rad: float, bounds: tuple) -> tuple:  # fmt: skip
    """One sim step of the commanded velocity integrated into the target pose, on a leash.

    An increment that would take the target further than ``leash_pos`` (per axis) / ``leash_rad`` from the
    actual pose (pos, orn) is dropped, so a blocked piece does not wind its target up; the target is never
    dragged by the piece. ``bounds`` = ((xlo, xhi), (ylo, yhi), (zlo, zhi)) clamps the position.
    Updates target_pos in place; returns the new target orientation.
    """
    for k in range(3):
        new = target_pos[k] + step_lin[k]
        if abs(new - pos[k]) <= leash_pos or abs(new - pos[k]) < abs(target_pos[k] - pos[k]):
            target_pos[k] = new
        lo, hi = bounds[k]
        target_pos[k] = min(hi, max(lo, target_pos[k]))
    to = quat_mul(dq, target_orn)
    new_err = quat_angle(to, orn)
    if new_err > leash_rad and new_err >= quat_angle(target_orn, orn):
        to = target_orn
    return fix_sign(to)


def observation(pos, orn, ft, pos_bounds: tuple, force_limit: float, torque_limit: float) -> np.ndarray:
    """The 13-D float32 observation: clipped position, quaternion, clipped force and torque."""
    (xlo, xhi), (ylo, yhi), (zlo, zhi) = pos_bounds
    f, t = force_limit, torque_limit
    return np.array(
        [
            min(xhi, max(xlo, pos[0])), min(yhi, max(ylo, pos[1])), min(zhi, max(zlo, pos[2])),
            orn[0], orn[1], orn[2], orn[3],
            *(min(f, max(-f, v)) for v in ft[:3]),
            *(min(t, max(-t, v)) for v in ft[3:]),
        ],
        dtype=np.float32,
    )  # fmt: skip


def step_info(d: float, success: bool, contact_force: float, safety: bool) -> dict[str, Any]:
    return {
        "is_success": bool(success),
        "distance": float(d),
        "contact_force": float(contact_force),
        "safety_stop": bool(safety),
    }


def rgb_frame(cid: int, size: tuple[int, int], eye, target) -> np.ndarray:
    """A TinyRenderer RGB frame [h, w, 3] uint8 (headless)."""
    w, h = size
    view = p.computeViewMatrix(cameraEyePosition=list(eye), cameraTargetPosition=list(target),
                               cameraUpVector=[0.0, 0.0, 1.0], physicsClientId=cid)  # fmt: skip
    proj = p.computeProjectionMatrixFOV(fov=45.0, aspect=w / h, nearVal=0.01, farVal=3.0)
    img = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=cid)
    rgba = np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)
    return np.ascontiguousarray(rgba[:, :, :3])


def disconnect(cid: int) -> int:
    """Disconnect a physics client (ignoring one already gone); returns -1 for the caller to store."""
    if cid >= 0:
        with contextlib.suppress(p.error):
            p.disconnect(physicsClientId=cid)
    return -1


def safety_stop_reward(d: float, steps_done: int, max_episode_steps: int) -> float:
    """The reward of the step a safety stop ends: -d for it and -d for every step the episode had left.

    A safety stop terminates (no bootstrap), so with -d per step alone, crashing early would save the
    rest of the episode's costs: a shortcut the agent learns to take. Charged as if the piece held still
    at distance d until the step limit, a stop is worth exactly what holding still is (undiscounted) and
    less than it once discounted, so it is never worth more than the best way of going on; the agent still
    prefers getting closer to either. A truncation (bootstrapped) would remove the shortcut too, but would
    make a stop free, and on a robot the force limit is a limit the policy should learn to respect.
    """
    remaining = max(int(max_episode_steps) - int(steps_done), 0)
    return -float(d) * (1 + remaining)
