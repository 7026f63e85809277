"""Hand-written controllers for gymnasium envs der has no scripted demonstrator for.

Use them to record demonstrations (``der demo record --task Pendulum-v1 --policy
examples.controllers:pendulum``); a controller maps an observation to an action in the env's own units.
They are deliberately simple: good enough to succeed often, not optimal.
"""

from __future__ import annotations

import math

import numpy as np


def pendulum(obs: np.ndarray) -> np.ndarray:
    """Pendulum-v1: pump energy towards the upright (energy shaping), then hold it there (PD).

    obs = [cos(theta), sin(theta), theta_dot] with theta = 0 upright; torque in [-2, 2]. With g = 10 and
    m = l = 1 the dynamics are theta'' = 15 sin(theta) + 3 u, so E = theta_dot^2 / 2 + 15 (cos(theta) - 1)
    is 0 exactly at rest upright.
    """
    cos_t, sin_t, omega = (float(v) for v in obs)
    theta = math.atan2(sin_t, cos_t)
    if cos_t > 0.85:  # close to upright: a PD hold
        u = -(10.0 * theta + 2.0 * omega)
    else:
        energy = 0.5 * omega**2 + 15.0 * (cos_t - 1.0)
        u = 2.0 * math.copysign(1.0, omega if omega != 0.0 else 1.0) * (1.0 if energy < 0.0 else -1.0)
    return np.array([max(-2.0, min(2.0, u))], dtype=np.float32)


def mountain_car(obs: np.ndarray) -> np.ndarray:
    """MountainCarContinuous-v0: push the way the car already moves, so every swing climbs higher."""
    velocity = float(obs[1])
    return np.array([1.0 if velocity >= 0.0 else -1.0], dtype=np.float32)
