"""Re-executing a demo: does the recorded action sequence still give the recorded episode?

Physics, BLAS and libm differ in the last bits between CPUs (an Intel Xeon and an AMD EPYC gave pose
drifts of 0 and 9.1e-13 m on the same 2,360-step peg-in-hole replay, issue 6), so bit-identical
re-execution can only be promised within one machine. Across machines a replay must reach the same
outcome (success, length, how it ended) with a pose within a physical tolerance; ``replay`` measures the
drift, ``ReplayResult.problems`` judges it.

Drift is measured on the observations as recorded (float32):
* der's assembly contract (13-D: position, quaternion, force/torque): the largest position error per
  axis in metres and the largest rotation between recorded and replayed orientation in radians;
* any other env: the largest observation error, relative to the recorded value where that exceeds 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.demos.files import Demo

ASSEMBLY_OBS_DIM = 13


@dataclass(frozen=True)
class Tolerance:
    """Largest drift a replay may show and still count as the same episode."""

    position_m: float = 1e-6
    orientation_rad: float = 1e-6
    obs: float = 1e-6


@dataclass
class ReplayResult:
    """What a replay did, next to what the demo recorded."""

    success: bool
    steps: int
    ended: str  # "terminated", "truncated" or "cut" (the actions ran out first)
    recorded_success: bool
    recorded_steps: int
    recorded_ended: str
    position_drift_m: float | None  # assembly tasks only
    orientation_drift_rad: float | None  # assembly tasks only
    obs_drift: float  # every env
    obs: np.ndarray = field(repr=False)  # the replayed observations, float32 [steps + 1, D]

    def problems(self, tol: Tolerance = Tolerance()) -> list[str]:
        """Why the replay differs from the demo (empty: it reproduces it within `tol`)."""
        out = []
        if self.success != self.recorded_success:
            out.append(f"success {self.success}, recorded {self.recorded_success}")
        if self.steps != self.recorded_steps or self.ended != self.recorded_ended:
            out.append(f"{self.ended} after {self.steps} steps, recorded {self.recorded_ended} after "
                       f"{self.recorded_steps}")  # fmt: skip
        if self.position_drift_m is not None:
            if self.position_drift_m > tol.position_m:
                out.append(f"position drift {self.position_drift_m:.3g} m > {tol.position_m:g} m")
            if self.orientation_drift_rad is not None and self.orientation_drift_rad > tol.orientation_rad:
                out.append(
                    f"orientation drift {self.orientation_drift_rad:.3g} rad > {tol.orientation_rad:g} rad"
                )
        elif self.obs_drift > tol.obs:
            out.append(f"observation drift {self.obs_drift:.3g} > {tol.obs:g}")
        return out

    def drift_text(self) -> str:
        if self.position_drift_m is not None:
            return f"pose drift {self.position_drift_m:.2g} m, {self.orientation_drift_rad:.2g} rad"
        return f"observation drift {self.obs_drift:.2g}"


def _ended(terminated: bool, truncated: bool) -> str:
    return "terminated" if terminated else ("truncated" if truncated else "cut")


def quaternion_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions, row-wise; exact 0 for identical rows.

    4 atan2(|q1 - q2|, |q1 + q2|) after aligning signs (q and -q are one rotation): unlike 2 acos(q1.q2),
    it does not turn float rounding near 1 into a spurious 1e-4 rad.
    """
    q1, q2 = np.asarray(q1, np.float64), np.asarray(q2, np.float64)
    sign = np.where(np.sum(q1 * q2, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    q2 = q2 * sign
    return 4.0 * np.arctan2(np.linalg.norm(q1 - q2, axis=-1), np.linalg.norm(q1 + q2, axis=-1))


def drift(recorded: np.ndarray, replayed: np.ndarray) -> tuple[float | None, float | None, float]:
    """(position drift m, orientation drift rad, observation drift) over the rows both have."""
    n = min(len(recorded), len(replayed))
    a = np.asarray(recorded[:n], np.float32).astype(np.float64)
    b = np.asarray(replayed[:n], np.float32).astype(np.float64)
    if n == 0:
        return None, None, 0.0
    obs_drift = float(np.max(np.abs(a - b) / np.maximum(1.0, np.abs(a))))
    if a.shape[1] != ASSEMBLY_OBS_DIM:
        return None, None, obs_drift
    position = float(np.max(np.abs(a[:, :3] - b[:, :3])))
    orientation = float(np.max(quaternion_angle(a[:, 3:7], b[:, 3:7])))
    return position, orientation, obs_drift


def replay(demo: Demo) -> ReplayResult:
    """Re-execute a demo's actions from its seed in its env; success by the demo's own rule."""
    from shared.envs import make_env

    env = make_env(demo.task, **demo.env_kwargs)
    rule = demo.rule()
    try:
        obs, _ = env.reset(seed=demo.seed)
        rows = [np.asarray(obs, np.float32)]
        terminated = truncated = False
        for a in demo.action:
            obs, reward, terminated, truncated, info = env.step(a)
            rule.update(reward, terminated, truncated, info)
            rows.append(np.asarray(obs, np.float32))
            if terminated or truncated:
                break
    finally:
        env.close()
    replayed = np.stack(rows)
    position, orientation, obs_drift = drift(demo.obs, replayed)
    return ReplayResult(
        success=rule.success(),
        steps=len(rows) - 1,
        ended=_ended(terminated, truncated),
        recorded_success=demo.success,
        recorded_steps=demo.steps,
        recorded_ended=_ended(demo.terminated, demo.truncated),
        position_drift_m=position,
        orientation_drift_rad=orientation,
        obs_drift=obs_drift,
        obs=replayed,
    )
