"""Domain randomisation shared by the PyBullet tasks (all off by default; FACTS.md's values when on).

``ft_noise`` (N, Nm): white-noise std on the force/torque reading, every observation.
``ft_bias`` (N, Nm): std of a bias on the force/torque reading, drawn once per episode.
``pose_noise`` (m, rad): std on the observed position and (as a small random rotation) orientation.
``friction_jitter``: relative friction change per episode, uniform in +-jitter.
Draws come from the env's ``np_random``, so a seed still reproduces an episode bit for bit.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from shared.envs.quat import fix_sign, quat_mul, rotvec_quat

DEFAULTS: dict[str, Any] = {
    "ft_noise": (0.5, 0.05),
    "ft_bias": (2.0, 0.2),
    "pose_noise": (0.001, 0.001),
    "friction_jitter": 0.1,
}
OFF: dict[str, Any] = {
    "ft_noise": (0.0, 0.0),
    "ft_bias": (0.0, 0.0),
    "pose_noise": (0.0, 0.0),
    "friction_jitter": 0.0,
}


def _pair(name: str, value: Any) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (force/position, torque/angle), got {value!r}") from None
    if not (a >= 0 and b >= 0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return a, b


class DomainRandomization:
    """Validated settings plus the per-episode bias; see the module docstring."""

    def __init__(self, enabled: bool = False, ft_noise: Any = None, ft_bias: Any = None,
                 pose_noise: Any = None, friction_jitter: float | None = None) -> None:  # fmt: skip
        base = DEFAULTS if enabled else OFF
        self.ft_noise = _pair("ft_noise", base["ft_noise"] if ft_noise is None else ft_noise)
        self.ft_bias = _pair("ft_bias", base["ft_bias"] if ft_bias is None else ft_bias)
        self.pose_noise = _pair("pose_noise", base["pose_noise"] if pose_noise is None else pose_noise)
        fj = float(base["friction_jitter"] if friction_jitter is None else friction_jitter)
        if not 0 <= fj < 1:
            raise ValueError(f"friction_jitter must be in [0, 1), got {fj}")
        self.friction_jitter = fj
        self.bias = [0.0] * 6

    def new_episode(self, rng: np.random.Generator, friction: float) -> float:
        """Draw this episode's F/T bias; return the episode's friction coefficient."""
        f = friction * (1.0 + float(rng.uniform(-1.0, 1.0)) * self.friction_jitter)
        fb, tb = self.ft_bias
        self.bias = [float(v) for v in rng.normal(0.0, 1.0, 6) * np.array([fb] * 3 + [tb] * 3)]
        return f

    def observe(self, rng: np.random.Generator, pos, orn, ft: list[float]):
        """(position, orientation, wrench) as the sensors report them."""
        ft = [v + b for v, b in zip(ft, self.bias, strict=True)]
        fn, tn = self.ft_noise
        if fn > 0 or tn > 0:
            noise = rng.normal(0.0, 1.0, 6) * np.array([fn] * 3 + [tn] * 3)
            ft = [v + float(n) for v, n in zip(ft, noise, strict=True)]
        pn, an = self.pose_noise
        if pn > 0:
            pos = [v + float(n) for v, n in zip(pos, rng.normal(0.0, pn, 3), strict=True)]
        if an > 0:
            orn = fix_sign(quat_mul(rotvec_quat(*(float(v) for v in rng.normal(0.0, an, 3))), orn))
        return pos, orn, ft
