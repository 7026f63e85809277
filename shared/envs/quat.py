"""Unit-quaternion helpers (xyzw, as PyBullet) shared by the PyBullet tasks."""

from __future__ import annotations

import math


def fix_sign(q) -> tuple[float, float, float, float]:
    x, y, z, w = q
    if w < 0.0:
        return -x, -y, -z, -w
    return x, y, z, w


def quat_mul(a, b) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def quat_angle(a, b) -> float:
    """Rotation angle (rad) between two unit quaternions."""
    dot = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(min(1.0, dot))


def rotvec_quat(wx: float, wy: float, wz: float) -> tuple[float, float, float, float]:
    ang = math.sqrt(wx * wx + wy * wy + wz * wz)
    if ang < 1e-15:
        return 0.0, 0.0, 0.0, 1.0
    s = math.sin(0.5 * ang) / ang
    return wx * s, wy * s, wz * s, math.cos(0.5 * ang)


def quat_rotvec(q) -> tuple[float, float, float]:
    """Rotation vector of a unit quaternion (shortest rotation)."""
    x, y, z, w = fix_sign(q)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-15:
        return 0.0, 0.0, 0.0
    ang = 2.0 * math.atan2(s, w)
    return x / s * ang, y / s * ang, z / s * ang


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def rotation_to_nearest(q, yaws) -> tuple[float, float, float]:
    """Rotation vector from orientation q to the nearest of the yaw-only goals Rz(yaw), yaw in ``yaws``."""
    conj = (-q[0], -q[1], -q[2], q[3])
    rots = [quat_rotvec(quat_mul(yaw_quat(yaw), conj)) for yaw in yaws]
    return min(rots, key=lambda r: r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
