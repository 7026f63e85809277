"""lap-joint: the paper's robot-less PyBullet half-lap (cross-lap) timber assembly task.

Geometry (lengths in metres)
----------------------------
Two timbers of square section ``w = 34.925 mm``. The **ground timber** (fixed) lies along the x axis with a
half-lap notch across its top face: a slot running along y, ``w + 2 c`` wide (in x) and ``17.46 mm`` deep.
The **held timber** lies along y with the mirror notch across its bottom face, ``w + 2 c`` wide (in y).
``c = 0.254 mm + variant mm`` is the clearance per side (notch variants 0/1/2/3 as in the original code;
the paper's task is variant 1, "straight corners, no chamfer, 1 mm tolerance"). Both timbers are
``length`` long (150 mm) and built from box collision shapes (compound multibodies). Assembled, the held
timber's notch ceiling rests on the ground timber's notch floor, its legs straddle the ground timber, and
top and bottom faces of the two timbers are (within 5 um) flush.

Frames
------
* World frame: z up. The **nominal** goal (ground timber un-randomised) is the world origin with identity
  orientation. The held piece's reference point (its base frame, also its centre of mass) is the centre of
  its notch ceiling; at the goal it sits on the centre of the ground timber's notch floor (the ground's top
  face is at z = 17.46 mm, its bottom at -17.465 mm). Per episode the ground timber is yawed uniformly
  in ``ground_yaw_range`` (default [-2, 0] deg) about the goal point and shifted uniformly by
  ``+-ground_xy_range`` (2 mm) in x and y, so the true goal ``goal_pos`` / ``goal_yaw`` differs from the
  origin and is **not** in the observation (the policy has to find it, e.g. by force feedback).
* Observation (13-D float32): ``[x, y, z, qx, qy, qz, qw, fx, fy, fz, tx, ty, tz]``: the held piece's
  reference point in the world frame, its orientation quaternion xyzw (sign fixed so qw >= 0), then the
  force (N) and torque (Nm, about the reference point) that the **environment exerts on the held piece**,
  in the world frame: pressing the held piece down onto the ground timber gives ``fz > 0``. It is read from
  the driving constraint (``getConstraintState``) and negated: in the quasi-static regime (zero gravity,
  slow motion) the contact wrench equals minus the constraint's wrench on the piece.
* Action (6-D, clipped to [-1, 1]): ``[vx, vy, vz, wx, wy, wz]``: world-frame linear velocity
  ``a[:3] * max_vel`` (m/s) and angular velocity ``a[3:] * max_rad`` (rad/s) of the held piece.

Control
-------
The held piece hangs on a ``JOINT_FIXED`` constraint to the world (``maxForce`` bounded, default 100 N).
Each sim step the constraint's target pose is integrated from the commanded velocity (``changeConstraint``);
the target is kept on a leash of ``leash_pos`` (1 mm) / ``leash_rad`` (0.02 rad) around the actual pose,
so a blocked piece does not wind up its target (the force stays at most ``max_force``). Gravity 0, 150
solver iterations, time step 1/250 s (FACTS).

Presets (``preset=``)
---------------------
* ``"paper"``: 1 sim step per decision, 4000 max steps, ``max_vel`` 0.01 m/s, ``max_rad`` 0.01 rad/s.
  The original started the held piece 0.24 m above; at 0.01 m/s x 4000 steps x 1/250 s = 0.16 m that is not
  even reachable, so both presets start ``init_height`` = 50 mm above the goal (kwarg; the held piece's legs
  then end about 15 mm above the ground timber's top).
* ``"fast"`` (default): 25 sim steps per decision (0.1 s), 300 max decisions, ``max_vel`` 0.005 m/s
  (0.5 mm per decision), ``max_rad`` 0.05 rad/s (5 mrad per decision).
Any explicit kwarg overrides the preset.

Domain randomisation (``shared/envs/randomization.py``; all off by default, ``domain_randomization=True``
turns on FACTS.md's values): ``ft_noise`` and ``ft_bias`` on the F/T reading, ``pose_noise`` on the observed
pose, ``friction_jitter`` per episode.

Reward, success, episodes
-------------------------
``d = ||p - goal_pos|| + 0.05 * orientation distance`` (rad; the angle to the nearer of the goal orientation
and its 180-degree turn about z, both timbers being symmetric). Each step's reward is ``-d``, plus
``success_reward`` (100) on success. Success (``info["is_success"]``, ``terminated=True``) is ``d <= eps``
(``success_eps`` 0.005); with 5 mm the held piece must be well inside the notch (its bottom at most 5 mm
above the notch floor, i.e. 12 mm below the ground's top). A contact-force safety limit: when the summed
contact normal force between the timbers (checked at the end of each decision) exceeds ``safety_force``
(200 N) the episode terminates as a failure with ``info["safety_stop"] = True``; its step's reward is
``-d * (1 + steps left)``, the rest of the episode charged at once as if the piece held still, so a stop
is never a shortcut (``bullet.safety_stop_reward``). Truncated after ``max_episode_steps`` decisions.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

from shared.envs.bullet import (
    advance_target,
    check_action,
)
from shared.envs.bullet_task import BulletTask
from shared.envs.quat import fix_sign as _fix_sign
from shared.envs.quat import quat_angle as _quat_angle
from shared.envs.quat import rotvec_quat as _rotvec_quat
from shared.envs.quat import yaw_quat

TIMBER_WIDTH = 0.034925
LAP_DEPTH = 0.01746
BASE_CLEARANCE = 0.000254

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"sim_steps_per_action": 1, "max_episode_steps": 4000, "max_vel": 0.01, "max_rad": 0.01},
    "fast": {"sim_steps_per_action": 25, "max_episode_steps": 300, "max_vel": 0.005, "max_rad": 0.05},
}


class LapJointEnv(BulletTask):
    """Half-lap timber joint in PyBullet (DIRECT, own client). See the module docstring."""

    def __init__(
        self,
        preset: str = "fast",
        variant: int = 1,
        sim_steps_per_action: int | None = None,
        max_episode_steps: int | None = None,
        max_vel: float | None = None,
        max_rad: float | None = None,
        time_step: float = 1.0 / 250.0,
        solver_iterations: int = 150,
        length: float = 0.15,
        init_height: float = 0.05,
        ground_xy_range: float = 0.002,
        ground_yaw_range: tuple[float, float] = (math.radians(-2.0), 0.0),
        max_force: float = 100.0,
        safety_force: float = 200.0,
        leash_pos: float = 0.001,
        leash_rad: float = 0.02,
        friction: float = 0.5,
        held_mass: float = 0.1,
        success_reward: float = 100.0,
        success_eps: float = 0.005,
        orientation_weight: float = 0.05,
        workspace_xy: float = 0.1,
        domain_randomization: bool = False,
        ft_noise: tuple[float, float] | None = None,
        ft_bias: tuple[float, float] | None = None,
        pose_noise: tuple[float, float] | None = None,
        friction_jitter: float | None = None,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (320, 240),
    ) -> None:
        super().__init__()
        if variant not in (0, 1, 2, 3):
            raise ValueError(f"variant must be 0, 1, 2 or 3, got {variant}")
        self._setup_task(
            PRESETS, preset, sim_steps_per_action=sim_steps_per_action, max_episode_steps=max_episode_steps,
            max_vel=max_vel, max_rad=max_rad, time_step=time_step, solver_iterations=solver_iterations,
            max_force=max_force, safety_force=safety_force, leash_pos=leash_pos, leash_rad=leash_rad,
            friction=friction, success_reward=success_reward, success_eps=success_eps,
            orientation_weight=orientation_weight, domain_randomization=domain_randomization,
            ft_noise=ft_noise, ft_bias=ft_bias, pose_noise=pose_noise, friction_jitter=friction_jitter,
            render_mode=render_mode, render_size=render_size,
            positive={"length": length, "init_height": init_height},
        )  # fmt: skip
        self.variant = int(variant)
        self.width = TIMBER_WIDTH
        self.depth = LAP_DEPTH
        self.clearance = BASE_CLEARANCE + 0.001 * self.variant
        self.length = float(length)
        self.init_height = float(init_height)
        self.ground_xy_range = float(ground_xy_range)
        self.ground_yaw_range = (float(ground_yaw_range[0]), float(ground_yaw_range[1]))
        self.held_mass = float(held_mass)
        self.workspace_xy = float(workspace_xy)
        self.workspace_z = (-0.05, self.init_height + 0.1)
        self._episode_friction = self.friction
        # Observation bounds: reported forces are clipped to them.
        w = self.workspace_xy
        self._set_spaces(((-w, w), (-w, w), self.workspace_z), torque_arm=self.length)

        self._cid = p.connect(p.DIRECT)
        self._ground = self._held = self._constraint = -1
        self.goal_pos = (0.0, 0.0, 0.0)
        self.goal_yaw = 0.0
        self._target_pos = [0.0, 0.0, self.init_height]
        self._target_orn = (0.0, 0.0, 0.0, 1.0)
        self._build(self.goal_pos, self.goal_yaw)

    # ------------------------------------------------------------------ scene
    def _box(self, half, pos) -> tuple[list[float], list[float]]:
        return [float(h) for h in half], [float(v) for v in pos]

    def _timber_shape(self, along_x: bool, notch_on_top: bool) -> int:
        """Compound box shape of a notched timber, in its reference frame (origin: goal point)."""
        w, dep, half_len = self.width, self.depth, 0.5 * self.length
        notch_half = 0.5 * w + self.clearance
        solid_h = w - dep
        boxes = []
        if notch_on_top:
            # Ground: full-length slab below the notch floor (z in [-solid_h, 0]), blocks beside the notch.
            boxes.append(self._box((half_len, 0.5 * w, 0.5 * solid_h), (0.0, 0.0, -0.5 * solid_h)))
            z_c, h_c = 0.5 * dep, 0.5 * dep
        else:
            # Held: full-length slab above the notch ceiling (z in [0, w - dep]), legs below (z in [-dep, 0]).
            boxes.append(self._box((half_len, 0.5 * w, 0.5 * solid_h), (0.0, 0.0, 0.5 * solid_h)))
            z_c, h_c = -0.5 * dep, 0.5 * dep
        seg_half = 0.5 * (half_len - notch_half)
        seg_c = notch_half + seg_half
        for sgn in (-1.0, 1.0):
            boxes.append(self._box((seg_half, 0.5 * w, h_c), (sgn * seg_c, 0.0, z_c)))
        if not along_x:
            boxes = [([h[1], h[0], h[2]], [c[1], c[0], c[2]]) for h, c in boxes]
        return p.createCollisionShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(boxes),
            halfExtents=[b[0] for b in boxes],
            collisionFramePositions=[b[1] for b in boxes],
            physicsClientId=self._cid,
        )

    def _timber_visual(self, along_x: bool, notch_on_top: bool, rgba) -> int:
        w, dep, half_len = self.width, self.depth, 0.5 * self.length
        notch_half = 0.5 * w + self.clearance
        solid_h = w - dep
        zs = -0.5 * solid_h if notch_on_top else 0.5 * solid_h
        zl = 0.5 * dep if notch_on_top else -0.5 * dep
        seg_half = 0.5 * (half_len - notch_half)
        seg_c = notch_half + seg_half
        boxes = [((half_len, 0.5 * w, 0.5 * solid_h), (0.0, 0.0, zs))]
        boxes += [((seg_half, 0.5 * w, 0.5 * dep), (s * seg_c, 0.0, zl)) for s in (-1.0, 1.0)]
        if not along_x:
            boxes = [((h[1], h[0], h[2]), (c[1], c[0], c[2])) for h, c in boxes]
        return p.createVisualShapeArray(
            shapeTypes=[p.GEOM_BOX] * len(boxes),
            halfExtents=[list(b[0]) for b in boxes],
            visualFramePositions=[list(b[1]) for b in boxes],
            rgbaColors=[list(rgba)] * len(boxes),
            physicsClientId=self._cid,
        )

    def _build(self, goal_pos, goal_yaw: float) -> None:
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step, numSolverIterations=self.solver_iterations, physicsClientId=cid
        )
        vis = self.render_mode == "rgb_array"
        self._ground = p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=self._timber_shape(along_x=True, notch_on_top=True),
            baseVisualShapeIndex=self._timber_visual(True, True, (0.8, 0.6, 0.4, 1.0)) if vis else -1,
            basePosition=list(goal_pos),
            baseOrientation=list(yaw_quat(goal_yaw)),
            physicsClientId=cid,
        )
        start = [0.0, 0.0, self.init_height]
        self._held = p.createMultiBody(
            baseMass=self.held_mass,
            baseCollisionShapeIndex=self._timber_shape(along_x=False, notch_on_top=False),
            baseVisualShapeIndex=self._timber_visual(False, False, (0.5, 0.35, 0.2, 1.0)) if vis else -1,
            basePosition=start,
            baseOrientation=[0.0, 0.0, 0.0, 1.0],
            physicsClientId=cid,
        )
        for body in (self._ground, self._held):
            p.changeDynamics(body, -1, lateralFriction=self._episode_friction, physicsClientId=cid)
        self._constraint = p.createConstraint(
            self._held,
            -1,
            -1,
            -1,
            p.JOINT_FIXED,
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0],
            start,
            childFrameOrientation=[0.0, 0.0, 0.0, 1.0],
            physicsClientId=cid,
        )
        p.changeConstraint(self._constraint, maxForce=self.max_force, physicsClientId=cid)
        self._target_pos = list(start)
        self._target_orn = (0.0, 0.0, 0.0, 1.0)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        u = rng.uniform(-1.0, 1.0, size=2)
        lo, hi = self.ground_yaw_range
        self.goal_yaw = float(rng.uniform(lo, hi)) if hi > lo else lo
        self.goal_pos = (float(u[0]) * self.ground_xy_range, float(u[1]) * self.ground_xy_range, 0.0)
        self._episode_friction = self.dr.new_episode(rng, self.friction)
        self._build(self.goal_pos, self.goal_yaw)
        self._ft = [0.0] * 6
        self._steps = 0
        pos, orn = self._pose()
        d = self._distance(pos, orn)
        return self._obs(pos, orn), self._info(d, False, 0.0, False)

    def step(self, action):
        ax, ay, az, wx, wy, wz = check_action(action)
        cid, dt = self._cid, self.time_step
        lin = self.max_vel * dt
        ang = self.max_rad * dt
        dq = _rotvec_quat(wx * ang, wy * ang, wz * ang)
        tp, bounds, step_lin = self._target_pos, self._bounds(), (ax * lin, ay * lin, az * lin)
        for _ in range(self.sim_steps_per_action):
            pos, orn = p.getBasePositionAndOrientation(self._held, physicsClientId=cid)
            self._target_orn = advance_target(
                tp, self._target_orn, pos, orn, step_lin, dq, self.leash_pos, self.leash_rad, bounds
            )
            p.changeConstraint(
                self._constraint,
                jointChildPivot=tp,
                jointChildFrameOrientation=self._target_orn,
                maxForce=self.max_force,
                physicsClientId=cid,
            )
            p.stepSimulation(physicsClientId=cid)

        # Constraint wrench on the held piece (world frame); the environment's wrench is minus it.
        cf = p.getConstraintState(self._constraint, physicsClientId=cid)
        self._ft = [-float(v) for v in cf]
        contact_force = 0.0
        for c in p.getContactPoints(self._held, self._ground, physicsClientId=cid):
            contact_force += c[9]
        pos, orn = self._pose()
        return self._finish_step(pos, orn, contact_force)

    def _camera(self):
        return (0.18, -0.22, 0.16), (0.0, 0.0, 0.01)

    # ------------------------------------------------------------------ helpers for tests / scripted
    def held_pose(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """(position, quaternion xyzw) of the held piece's reference point, world frame."""
        return self._pose()

    def set_held_pose(self, position, yaw: float = 0.0) -> np.ndarray:
        """Teleport the held piece (and its constraint target) for tests; returns the observation."""
        orn = yaw_quat(yaw)
        p.resetBasePositionAndOrientation(self._held, list(position), orn, physicsClientId=self._cid)
        p.resetBaseVelocity(self._held, [0, 0, 0], [0, 0, 0], physicsClientId=self._cid)
        self._target_pos = [float(v) for v in position]
        self._target_orn = orn
        p.changeConstraint(
            self._constraint,
            jointChildPivot=self._target_pos,
            jointChildFrameOrientation=orn,
            physicsClientId=self._cid,
        )
        self._ft = [0.0] * 6
        pos, q = self._pose()
        return self._obs(pos, q)

    # ------------------------------------------------------------------ internals
    def _pose(self):
        pos, orn = p.getBasePositionAndOrientation(self._held, physicsClientId=self._cid)
        return pos, _fix_sign(orn)

    def _distance(self, pos, orn) -> float:
        g = self.goal_pos
        dp = math.sqrt((pos[0] - g[0]) ** 2 + (pos[1] - g[1]) ** 2 + (pos[2] - g[2]) ** 2)
        ang = min(
            _quat_angle(orn, yaw_quat(self.goal_yaw)), _quat_angle(orn, yaw_quat(self.goal_yaw + math.pi))
        )
        return dp + self.orientation_weight * ang
