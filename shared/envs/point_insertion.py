"""point-insertion: a fast, analytic (pure numpy / scalar math) stand-in for the PyBullet peg-in-hole task.

Same contract as the paper's task, so every service and test can run against it without a simulator.

Frames and units
----------------
* Task frame: origin at the **fully inserted goal pose** of the peg tip (centre of the peg's bottom face),
  z up. The hole's top surface is the plane ``z = depth``; the hole axis is the z axis; the hole bottom is
  ``z = 0``. Lengths in metres, angles in radians, forces in newtons, torques in newton-metres.
* Observation (13-D float32): ``[x, y, z, qx, qy, qz, qw, fx, fy, fz, tx, ty, tz]``

  - ``x, y, z``: peg tip position in the task frame (so the goal is ``(0, 0, 0)``).
  - ``qx, qy, qz, qw``: peg orientation quaternion (``Rz(yaw) Ry(pitch) Rx(roll)``), sign fixed so qw >= 0.
    The goal orientation is the identity, up to the square peg's 90-degree symmetry about z.
  - ``fx, fy, fz``: the contact force the environment (hole surface, chamfer, walls, bottom) exerts **on the
    peg**, in the task frame: pressing the peg down onto the surface gives ``fz > 0``.
  - ``tx, ty, tz``: the torque of those contact forces about the wrist sensor (on the peg axis,
    ``peg_length`` above the tip), plus the reaction torques of blocked rotations (approximate model).

* Action (6-D, clipped to [-1, 1]): ``[vx, vy, vz, wx, wy, wz]``; linear velocity ``a[:3] * max_lin_vel``
  (m/s) of the peg and angular velocity ``a[3:] * max_ang_vel`` (rad/s), both applied for ``dt`` seconds.
  The angular velocity is integrated as roll/pitch/yaw rates (exact for the small roll/pitch the task lives
  at).

Physics (kinematic, analytic)
-----------------------------
The peg moves exactly as commanded unless that pose is infeasible; then it is projected back onto the
feasible set and the contact force is ``stiffness * (feasible - commanded)`` plus Coulomb-like friction
``mu * |normal force|`` opposing the sliding velocity. Per lateral axis ``u`` in {x, y} (offset from the
hole axis) and tip height ``h = z - depth`` relative to the hole's top surface:

* above the surface (``h >= 0``) the peg is free;
* below it, ``|u| <= room + min(chamfer, max(0, chamfer + h))`` where
  ``room = clearance - half_width * (|cos psi| + |sin psi| - 1)`` and ``psi`` is the yaw error modulo 90 deg.
  A yaw-misaligned square peg therefore needs extra room (at 1 mm clearance and 17.5 mm half width the yaw
  tolerance is about 3.3 deg), and a 45-degree chamfer ``chamfer`` wide guides a peg pressed down near
  the axis towards it;
* the peg can enter the hole only with a tilt (roll/pitch) of at most ``max_tilt_in_hole``; inside the hole
  tilt beyond it and yaw changes that the walls do not allow are blocked (reaction torque
  ``rot_stiffness * blocked angle``); inside the chamfer zone a yaw change that needs room lifts the peg;
* the hole bottom stops the peg at ``z = 0``.

Reward, success, episodes
-------------------------
``d = ||p|| + 0.05 * orientation distance`` (rad, the angle to the nearest of the four symmetric goal
orientations). Each step's reward is ``-d``, plus ``success_reward`` on success. Success
(``info["is_success"]``, and ``terminated=True``) is ``d <= success_eps`` with the peg actually inserted
(tip inside the hole, below the chamfer). Episodes are truncated after ``max_episode_steps`` decisions.

Initial state (seeded through ``reset(seed=...)``): tip ``init_height`` above the surface, xy offset uniform
in ``+-init_xy_range`` per axis, yaw uniform in ``[-init_yaw_range, init_yaw_range)`` (default 45 deg: the
real task's ``[0, 360)`` deg is the same set of poses under the 90-degree symmetry), roll/pitch uniform in
``+-init_tilt_range`` (default 0).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

_QUARTER = 0.5 * math.pi
_COS45 = math.cos(math.pi / 4)
# (sin, cos) of half of k * 90 deg, k = 0..3: the four symmetric goal quaternions (0, 0, s, c).
_GOAL_HALF = tuple((math.sin(k * math.pi / 4), math.cos(k * math.pi / 4)) for k in range(4))


def wrap_quarter(angle: float) -> float:
    """Angle modulo 90 deg, in [-45, 45) deg."""
    return (angle + 0.25 * math.pi) % _QUARTER - 0.25 * math.pi


def euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Quaternion xyzw of Rz(yaw) Ry(pitch) Rx(roll), sign fixed so that w >= 0."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    qx = sr * cp * cy - cr * sp * sy
    qy = cr * sp * cy + sr * cp * sy
    qz = cr * cp * sy - sr * sp * cy
    qw = cr * cp * cy + sr * sp * sy
    if qw < 0.0:
        return -qx, -qy, -qz, -qw
    return qx, qy, qz, qw


def quat_to_euler(qx: float, qy: float, qz: float, qw: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a quaternion xyzw, inverse of :func:`euler_to_quat`."""
    roll = math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy))
    s = 2.0 * (qw * qy - qz * qx)
    pitch = math.asin(max(-1.0, min(1.0, s)))
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    return roll, pitch, yaw


def symmetric_orientation_distance(qx: float, qy: float, qz: float, qw: float) -> float:
    """Rotation angle (rad) from the quaternion to the nearest goal orientation Rz(k * 90 deg)."""
    best = 0.0
    for s, c in _GOAL_HALF:
        dot = abs(qz * s + qw * c)
        if dot > best:
            best = dot
    return 2.0 * math.acos(min(1.0, best))


class PointInsertionEnv(gym.Env):
    """Square peg into a square, chamfered hole; kinematic and analytic. See the module docstring."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        max_episode_steps: int = 100,
        dt: float = 0.1,
        max_lin_vel: float = 0.02,
        max_ang_vel: float = 0.5,
        half_width: float = 0.0175,
        clearance: float = 0.001,
        chamfer: float = 0.002,
        depth: float = 0.02,
        peg_length: float = 0.05,
        max_tilt_in_hole: float = 0.05,
        max_tilt: float = 0.3,
        stiffness: float = 1.0e4,
        rot_stiffness: float = 5.0,
        friction: float = 0.3,
        success_reward: float = 1000.0,
        success_eps: float = 0.005,
        orientation_weight: float = 0.05,
        init_height: tuple[float, float] = (0.02, 0.04),
        init_xy_range: float = 0.015,
        init_yaw_range: float = math.pi / 4,
        init_tilt_range: float = 0.0,
        workspace_xy: float = 0.05,
        workspace_z: float = 0.12,
        ft_noise_std: float = 0.0,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        for name, value in (
            ("dt", dt),
            ("max_lin_vel", max_lin_vel),
            ("max_ang_vel", max_ang_vel),
            ("half_width", half_width),
            ("clearance", clearance),
            ("depth", depth),
            ("peg_length", peg_length),
            ("max_tilt_in_hole", max_tilt_in_hole),
            ("max_tilt", max_tilt),
            ("stiffness", stiffness),
            ("success_eps", success_eps),
        ):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if chamfer < 0 or chamfer >= depth:
            raise ValueError(f"chamfer must be in [0, depth), got {chamfer}")
        lo_h, hi_h = float(init_height[0]), float(init_height[1])
        if not 0 <= lo_h <= hi_h or depth + hi_h > workspace_z:
            raise ValueError(
                f"init_height must be 0 <= lo <= hi with depth + hi <= workspace_z, got {init_height}"
            )
        if init_xy_range < 0 or init_xy_range > workspace_xy:
            raise ValueError(f"init_xy_range must be in [0, workspace_xy], got {init_xy_range}")
        if render_mode is not None:
            raise ValueError("point-insertion has no render modes")
        self.render_mode = render_mode

        self.max_episode_steps = int(max_episode_steps)
        self.dt = float(dt)
        self.max_lin_vel = float(max_lin_vel)
        self.max_ang_vel = float(max_ang_vel)
        self.half_width = float(half_width)
        self.clearance = float(clearance)
        self.chamfer = float(chamfer)
        self.depth = float(depth)
        self.peg_length = float(peg_length)
        self.max_tilt_in_hole = float(max_tilt_in_hole)
        self.max_tilt = float(max_tilt)
        self.stiffness = float(stiffness)
        self.rot_stiffness = float(rot_stiffness)
        self.friction = float(friction)
        self.success_reward = float(success_reward)
        self.success_eps = float(success_eps)
        self.orientation_weight = float(orientation_weight)
        self.init_height = (lo_h, hi_h)
        self.init_xy_range = float(init_xy_range)
        self.init_yaw_range = float(init_yaw_range)
        self.init_tilt_range = float(init_tilt_range)
        self.workspace_xy = float(workspace_xy)
        self.workspace_z = float(workspace_z)
        self.ft_noise_std = float(ft_noise_std)

        # Largest force/torque the model can report (used for the observation bounds; readings are clipped).
        step_len = self.max_lin_vel * self.dt * math.sqrt(3.0) + self.depth + self.chamfer
        self.max_force = (
            self.stiffness * step_len * (1.0 + self.friction) * 2.0 + 10.0 * self.ft_noise_std + 1.0
        )
        self.max_torque = (
            self.max_force * (self.peg_length + 2.0 * self.half_width)
            + self.rot_stiffness * self.max_ang_vel * self.dt * 3.0
            + 1.0
        )
        f, t = self.max_force, self.max_torque
        wxy, wz = self.workspace_xy, self.workspace_z
        low = np.array([-wxy, -wxy, 0.0, -1, -1, -1, 0, -f, -f, -f, -t, -t, -t], dtype=np.float32)
        high = np.array([wxy, wxy, wz, 1, 1, 1, 1, f, f, f, t, t, t], dtype=np.float32)
        self.observation_space = spaces.Box(low=low, high=high, dtype=np.float32)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(6,), dtype=np.float32)

        # State (python floats: scalar math is far faster than tiny numpy arrays).
        self._x = self._y = self._z = 0.0
        self._roll = self._pitch = self._yaw = 0.0
        self._ft = [0.0] * 6
        self._steps = 0

    # ------------------------------------------------------------------ geometry helpers
    def _room(self, yaw: float) -> float:
        """Lateral room per axis below the chamfer for the current yaw error (may be negative)."""
        psi = wrap_quarter(yaw)
        return self.clearance - self.half_width * (abs(math.cos(psi)) + abs(math.sin(psi)) - 1.0)

    def _allowed(self, h: float, room: float) -> float:
        """Largest feasible |u| at tip height h (< 0) relative to the top surface."""
        return room + min(self.chamfer, max(0.0, self.chamfer + h))

    def _project_axis(self, s: float, h: float, room: float) -> tuple[float, float, int]:
        """Project an infeasible (|u| = s, h < 0) point onto the feasible set of one axis.

        Returns (s', h', kind) with kind 1 = flat surface, 2 = chamfer/wall.
        """
        c = self.chamfer
        # Flat surface: lift to h = 0 (always feasible).
        best_s, best_h, best_d, kind = s, 0.0, -h, 1
        # Chamfer slope s = room + c + h for h in [-c, 0].
        if c > 0.0 and room + c > 0.0:
            k = room + c
            t = 0.5 * (s - h - k)
            ps, ph = s - t, h + t
            if ph > 0.0:
                ps, ph = k, 0.0
            elif ph < -c:
                ps, ph = room, -c
            if ps < 0.0:  # the slope meets the axis (room < 0): the peg's corners rest on the chamfer
                ps, ph = 0.0, -k
            if ps >= 0.0:
                d = math.hypot(s - ps, h - ph)
                if d < best_d:
                    best_s, best_h, best_d, kind = ps, ph, d, 2
        # Wall s = room for h <= -c.
        if room >= 0.0 and h <= -c:
            d = s - room
            if d < best_d:
                best_s, best_h, best_d, kind = room, h, d, 2
        return best_s, best_h, kind

    def _feasible(self, x: float, y: float, h: float, room: float) -> bool:
        if h >= 0.0:
            return True
        a = self._allowed(h, room)
        return abs(x) <= a + 1e-12 and abs(y) <= a + 1e-12

    def _tilt(self, roll: float, pitch: float) -> float:
        return math.sqrt(roll * roll + pitch * pitch)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        u = rng.uniform(-1.0, 1.0, size=5)
        self._x = float(u[0]) * self.init_xy_range
        self._y = float(u[1]) * self.init_xy_range
        self._z = self.depth + float(rng.uniform(self.init_height[0], self.init_height[1]))
        self._yaw = float(u[2]) * self.init_yaw_range
        self._roll = float(u[3]) * self.init_tilt_range
        self._pitch = float(u[4]) * self.init_tilt_range
        self._ft = [0.0] * 6
        self._steps = 0
        return self._obs(), self._info(self._distance()[0], False, False)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != 6:
            raise ValueError(f"action must have 6 components, got shape {np.shape(action)}")
        ax, ay, az, wx, wy, wz = np.clip(np.nan_to_num(a), -1.0, 1.0).tolist()
        dt = self.dt
        lin = self.max_lin_vel * dt
        ang = self.max_ang_vel * dt
        depth = self.depth
        fx = fy = fz = 0.0
        tx = ty = tz = 0.0
        contact = False

        x, y, z = self._x, self._y, self._z
        h = z - depth
        below = h < 0.0

        # ---- orientation
        roll_c = self._roll + wx * ang
        pitch_c = self._pitch + wy * ang
        yaw_c = self._yaw + wz * ang
        tilt_lim = self.max_tilt_in_hole if below else self.max_tilt
        tilt = self._tilt(roll_c, pitch_c)
        roll_n, pitch_n = roll_c, pitch_c
        if tilt > tilt_lim:
            scale = tilt_lim / tilt
            roll_n, pitch_n = roll_c * scale, pitch_c * scale
            if below:
                tx -= self.rot_stiffness * (roll_c - roll_n)
                ty -= self.rot_stiffness * (pitch_c - pitch_n)
                contact = True
        yaw_n = yaw_c
        if below:
            room_n = self._room(yaw_c)
            if not self._feasible(x, y, h, room_n):
                if h < -self.chamfer:
                    # Deep in the hole: the walls block the rotation.
                    yaw_n = self._yaw
                    tz -= self.rot_stiffness * (yaw_c - yaw_n)
                    contact = True
                else:
                    # In the chamfer zone: the rotation lifts the peg along the chamfer.
                    h_need = max(abs(x), abs(y)) - room_n - self.chamfer
                    h_new = min(0.0, h_need)
                    fz += self.stiffness * (h_new - h)
                    h = h_new
                    z = h + depth
                    contact = True
        self._roll, self._pitch, self._yaw = roll_n, pitch_n, yaw_n
        room = self._room(yaw_n)
        closed = self._tilt(roll_n, pitch_n) > self.max_tilt_in_hole + 1e-12

        # ---- position
        wxy = self.workspace_xy
        xc = min(wxy, max(-wxy, x + ax * lin))
        yc = min(wxy, max(-wxy, y + ay * lin))
        zc = min(self.workspace_z, z + az * lin)
        hc = zc - depth
        xn, yn, hn = xc, yc, hc
        lever_x = lever_y = 0.0  # lateral point (relative to the peg axis) where the vertical force acts
        if hn < 0.0:
            if closed and h >= 0.0:
                hn = 0.0  # a tilted peg cannot enter: the surface (or the hole's rim) holds it
            else:
                for _ in range(3):
                    if self._feasible(xn, yn, hn, room):
                        break
                    a_lim = self._allowed(hn, room)
                    if abs(xn) > a_lim + 1e-12:
                        s, hn, kind = self._project_axis(abs(xn), hn, room)
                        xn = math.copysign(s, xn)
                        if kind == 2 and s > 0.0:
                            lever_x = math.copysign(self.half_width, xn)
                        if hn >= 0.0:
                            break
                    a_lim = self._allowed(hn, room)
                    if hn < 0.0 and abs(yn) > a_lim + 1e-12:
                        s, hn, kind = self._project_axis(abs(yn), hn, room)
                        yn = math.copysign(s, yn)
                        if kind == 2 and s > 0.0:
                            lever_y = math.copysign(self.half_width, yn)
                        if hn >= 0.0:
                            break
                if not self._feasible(xn, yn, hn, room):
                    xn, yn, hn = x, y, h  # fall back to the (feasible) pose before the step
            if hn < -depth:
                hn = -depth  # hole bottom
        if hn >= 0.0 and hc < 0.0 and hn < 1e-12:
            # Resting on the flat surface: the vertical force acts on the part of the face the surface holds.
            opening = self.half_width + self.clearance + self.chamfer
            ux, uy = abs(xn), abs(yn)
            if ux - self.half_width < opening and uy - self.half_width < opening:
                if ux >= uy and ux + self.half_width > opening:
                    lever_x = math.copysign(0.5 * (opening + ux + self.half_width) - ux, xn)
                elif uy + self.half_width > opening:
                    lever_y = math.copysign(0.5 * (opening + uy + self.half_width) - uy, yn)
        dx, dy, dh = xn - xc, yn - yc, hn - hc
        corr = math.sqrt(dx * dx + dy * dy + dh * dh)
        cfx = cfy = cfz = 0.0
        if corr > 1e-12:
            contact = True
            k = self.stiffness
            cfx, cfy, cfz = k * dx, k * dy, k * dh
            # Friction opposing the tangential part of the commanded velocity.
            nx, ny, nz = dx / corr, dy / corr, dh / corr
            vx, vy, vz = ax * lin, ay * lin, az * lin
            vn = vx * nx + vy * ny + vz * nz
            tvx, tvy, tvz = vx - vn * nx, vy - vn * ny, vz - vn * nz
            tv = math.sqrt(tvx * tvx + tvy * tvy + tvz * tvz)
            if tv > 1e-9:
                mag = self.friction * k * corr / tv
                cfx -= mag * tvx
                cfy -= mag * tvy
                cfz -= mag * tvz
        fx += cfx
        fy += cfy
        fz += cfz
        # Torque about the wrist sensor (peg_length above the tip, on the peg axis): r x F with the lateral
        # forces acting at the tip's level and the vertical one at (lever_x, lever_y) from the peg axis.
        L = self.peg_length
        tx += L * fy + lever_y * fz
        ty += -L * fx - lever_x * fz

        self._x, self._y, self._z = xn, yn, hn + depth
        if self.ft_noise_std > 0.0:
            n = self.np_random.normal(0.0, self.ft_noise_std, size=6)
            fx, fy, fz = fx + n[0], fy + n[1], fz + n[2]
            tx, ty, tz = tx + 0.1 * n[3], ty + 0.1 * n[4], tz + 0.1 * n[5]
        f, t = self.max_force, self.max_torque
        self._ft = [
            min(f, max(-f, fx)),
            min(f, max(-f, fy)),
            min(f, max(-f, fz)),
            min(t, max(-t, tx)),
            min(t, max(-t, ty)),
            min(t, max(-t, tz)),
        ]

        self._steps += 1
        d, inserted = self._distance()
        success = inserted and d <= self.success_eps
        reward = -d + (self.success_reward if success else 0.0)
        terminated = success
        truncated = (not terminated) and self._steps >= self.max_episode_steps
        return self._obs(), float(reward), terminated, truncated, self._info(d, success, contact)

    def set_pose(self, position, rpy=(0.0, 0.0, 0.0)) -> np.ndarray:
        """Place the peg (task-frame tip position, roll/pitch/yaw) for tests and debugging; returns the obs.

        The pose is not checked against the hole's walls: give a feasible one.
        """
        self._x, self._y, self._z = (float(v) for v in position)
        self._roll, self._pitch, self._yaw = (float(v) for v in rpy)
        self._ft = [0.0] * 6
        return self._obs()

    # ------------------------------------------------------------------ internals
    def _distance(self) -> tuple[float, bool]:
        """(d, inserted): weighted distance to the goal; is the tip in the hole, below the chamfer."""
        x, y, z = self._x, self._y, self._z
        qx, qy, qz, qw = euler_to_quat(self._roll, self._pitch, self._yaw)
        pos = math.sqrt(x * x + y * y + z * z)
        d = pos + self.orientation_weight * symmetric_orientation_distance(qx, qy, qz, qw)
        inserted = z < self.depth - self.chamfer and self._feasible(
            x, y, z - self.depth, self._room(self._yaw)
        )
        return d, inserted

    def _obs(self) -> np.ndarray:
        qx, qy, qz, qw = euler_to_quat(self._roll, self._pitch, self._yaw)
        ft = self._ft
        return np.array(
            [self._x, self._y, self._z, qx, qy, qz, qw, ft[0], ft[1], ft[2], ft[3], ft[4], ft[5]],
            dtype=np.float32,
        )

    def _info(self, d: float, success: bool, contact: bool) -> dict[str, Any]:
        return {"is_success": bool(success), "distance": float(d), "contact": bool(contact)}
