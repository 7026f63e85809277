"""peg-in-hole: the paper's PyBullet task, a KUKA LBR iiwa inserting a square peg into a chamfered hole.

Scene (lengths in metres)
-------------------------
* A KUKA LBR iiwa (``pybullet_data`` ``kuka_iiwa/model.urdf``), base fixed at the world origin, flange
  pointing down. Between its flange (link 7) and the peg sits a 6-axis force/torque sensor: a
  ``JOINT_FIXED`` constraint with bounded force (``max_force``, default 100 N), i.e. a slightly compliant
  wrist; the wrench it transmits is the sensor reading.
* A square peg 35.07 x 35.18 mm (FACTS.md), ``peg_length`` (100 mm) long. Its reference point is the
  **tip**: the centre of its bottom face.
* A block ``block_height`` (67 mm) tall with a blind square hole 36.57 x 36.30 mm (0.75 / 0.56 mm
  clearance per side) and ``hole_depth`` (40 mm) deep, a 45-degree ``chamfer`` (3 mm) around its mouth.
  The hole's centre is ``hole_xy`` (0.55, 0) in the world.

Frames and units
----------------
* **Task frame**: the world frame translated to the goal, the tip of the fully inserted peg (centre of the
  hole floor); z up, axes parallel to the hole's sides. The hole's mouth is at ``z = hole_depth``.
* Observation (13-D float32): ``[x, y, z, qx, qy, qz, qw, fx, fy, fz, tx, ty, tz]``: the peg tip in the
  task frame; the peg's orientation quaternion xyzw (sign fixed so qw >= 0; identity = upright and aligned
  with the hole); the force (N) and torque (Nm) that the **environment exerts on the peg**, measured at the
  wrist sensor and expressed in task-frame axes, torques about the sensor point (the peg's top face
  centre). Pressing the peg down onto the block gives ``fz > 0``; pushing it in +x against a wall gives
  ``fx < 0``.
* Action (6-D, clipped to [-1, 1]): task-frame linear velocity ``a[:3] * max_vel`` (m/s) of the peg tip and
  angular velocity ``a[3:] * max_rad`` (rad/s) of the peg.

Control
-------
Each sim step the commanded velocity is integrated into a target peg pose, kept on a leash of
``leash_pos`` / ``leash_rad`` around the actual pose (a blocked peg does not wind up its target); the flange
pose that puts the peg there is solved by PyBullet's damped least-squares IK within the joint limits
(null space pulled towards the start configuration) and sent as joint position targets with bounded motor
torques. Gravity 0, 150 solver iterations, 1/250 s time step (FACTS.md).

Presets (``preset=``)
---------------------
* ``"paper"``: 1 sim step per decision, 4,000 decisions, ``max_vel`` 0.01 m/s, ``max_rad`` 0.1 rad/s.
  The paper's 0.01 rad/s turns the peg at most 9 degrees in an episode while the initial yaw needs up to 45
  (the nearest of the four symmetric goal yaws), so ~80% of the episodes would be unsolvable; 0.1 rad/s
  is the smallest round figure that leaves time to turn 45 degrees and insert.
* ``"fast"`` (default): 25 sim steps per decision (0.1 s), 200 decisions, the same physical velocities
  (1 mm and 10 mrad per decision).
Any explicit kwarg overrides the preset.

Reward, success, episodes
-------------------------
``d = ||tip|| + 0.05 * orientation distance`` (rad, the angle to the nearest of the four goal orientations
under the square peg's 90-degree symmetry). Each step's reward is ``-d``, plus ``success_reward`` (1000)
on success; success (``info["is_success"]``, ``terminated=True``) is ``d <= success_eps`` (5 mm): the tip
at most about 5 mm above the floor of a 40 mm hole. When the summed contact normal force on the peg
exceeds ``safety_force`` (300 N) the episode terminates as a failure with ``info["safety_stop"] = True``.
Its step's reward is ``-d * (1 + steps left)``: the rest of the episode charged at once, as if the peg
held still, so a stop is never a shortcut (``bullet.safety_stop_reward``).
Truncated after ``max_episode_steps`` decisions.

Initial state: the peg upright, its tip ``init_height`` (15 mm) above the hole's mouth on the hole axis; its
yaw uniform in [0, 360) degrees: the peg sits in the gripper at that angle, so the arm starts in the same
configuration every episode (the rest is fixed, as in the paper).

Domain randomisation (``shared/envs/randomization.py``; all off by default, ``domain_randomization=True``
turns on FACTS.md's values):
``ft_noise`` (N, Nm) white noise std and ``ft_bias`` (N, Nm) per-episode bias std on the F/T reading,
``pose_noise`` (m, rad) std on the observed position and quaternion, ``friction_jitter`` (relative,
uniform per episode).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p
import pybullet_data

from shared.envs.bullet import (
    advance_target,
    check_action,
)
from shared.envs.bullet_task import BulletTask
from shared.envs.ik import dls_step
from shared.envs.quat import fix_sign as _fix_sign
from shared.envs.quat import quat_angle as _quat_angle
from shared.envs.quat import quat_mul as _quat_mul
from shared.envs.quat import quat_rotvec as _quat_rotvec
from shared.envs.quat import rotvec_quat as _rotvec_quat
from shared.envs.quat import yaw_quat

PEG_SIZE = (0.03507, 0.03518)
HOLE_SIZE = (0.03657, 0.03630)
ARM_JOINTS = tuple(range(7))
FLANGE_LINK = 6
FLIP = (0.0, 1.0, 0.0, 0.0)  # 180 degrees about y: the flange's z axis pointing down
# A natural elbow-up configuration near the start pose; the start pose is solved from it and the IK's
# null space is pulled towards it.
REST_POSE = (0.0, 0.55, 0.0, -1.45, 0.0, 1.15, 0.0)
_REST = np.array(REST_POSE)
_ORIGIN, _ZEROS7 = [0.0, 0.0, 0.0], [0.0] * 7

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"sim_steps_per_action": 1, "max_episode_steps": 4000, "max_vel": 0.01, "max_rad": 0.1},
    "fast": {"sim_steps_per_action": 25, "max_episode_steps": 200, "max_vel": 0.01, "max_rad": 0.1},
}


def _yaw_sym_distance(q) -> float:
    """Angle (rad) from q to the nearest of the four goal orientations Rz(k * 90 deg)."""
    return min(_quat_angle(q, yaw_quat(k * 0.5 * math.pi)) for k in range(4))


class PegInHoleEnv(BulletTask):
    """KUKA iiwa peg-in-hole in PyBullet (DIRECT, its own client). See the module docstring."""

    def __init__(
        self,
        preset: str = "fast",
        sim_steps_per_action: int | None = None,
        max_episode_steps: int | None = None,
        max_vel: float | None = None,
        max_rad: float | None = None,
        time_step: float = 1.0 / 250.0,
        solver_iterations: int = 150,
        peg_length: float = 0.1,
        block_height: float = 0.067,
        hole_depth: float = 0.04,
        chamfer: float = 0.003,
        clearance_scale: float = 1.0,
        hole_xy: tuple[float, float] = (0.55, 0.0),
        init_height: float = 0.015,
        init_yaw_range: tuple[float, float] = (0.0, 2.0 * math.pi),
        max_force: float = 100.0,
        safety_force: float = 300.0,
        joint_force: float = 300.0,
        ik_damping: float = 0.01,
        leash_pos: float = 0.001,
        leash_rad: float = 0.02,
        friction: float = 0.5,
        peg_mass: float = 0.2,
        success_reward: float = 1000.0,
        success_eps: float = 0.005,
        orientation_weight: float = 0.05,
        workspace: float = 0.05,
        domain_randomization: bool = False,
        ft_noise: tuple[float, float] | None = None,
        ft_bias: tuple[float, float] | None = None,
        pose_noise: tuple[float, float] | None = None,
        friction_jitter: float | None = None,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (320, 240),
        camera_distance: float = 0.8,
    ) -> None:
        super().__init__()
        self._setup_task(
            PRESETS, preset, sim_steps_per_action=sim_steps_per_action, max_episode_steps=max_episode_steps,
            max_vel=max_vel, max_rad=max_rad, time_step=time_step, solver_iterations=solver_iterations,
            max_force=max_force, safety_force=safety_force, leash_pos=leash_pos, leash_rad=leash_rad,
            friction=friction, success_reward=success_reward, success_eps=success_eps,
            orientation_weight=orientation_weight, domain_randomization=domain_randomization,
            ft_noise=ft_noise, ft_bias=ft_bias, pose_noise=pose_noise, friction_jitter=friction_jitter,
            render_mode=render_mode, render_size=render_size,
            positive={"peg_length": peg_length, "block_height": block_height, "hole_depth": hole_depth,
                      "clearance_scale": clearance_scale, "init_height": init_height,
                      "joint_force": joint_force, "workspace": workspace},
        )  # fmt: skip
        if not 0 < hole_depth < block_height:
            raise ValueError(f"hole_depth must be in (0, block_height={block_height}), got {hole_depth}")
        if not 0 <= chamfer < 0.01:
            raise ValueError(f"chamfer must be in [0, 0.01) m, got {chamfer}")
        lo, hi = (float(v) for v in init_yaw_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise ValueError(
                f"init_yaw_range must be finite (low, high) with low <= high, got {init_yaw_range}"
            )
        self.peg_length = float(peg_length)
        self.block_height = float(block_height)
        self.hole_depth = float(hole_depth)
        self.chamfer = float(chamfer)
        # Hole half sizes; clearance_scale scales the clearance per side (1 = FACTS.md's hole).
        self.peg_half = (0.5 * PEG_SIZE[0], 0.5 * PEG_SIZE[1])
        self.hole_half = tuple(
            ph + clearance_scale * (0.5 * hs - ph) for ph, hs in zip(self.peg_half, HOLE_SIZE, strict=True)
        )
        self.hole_xy = (float(hole_xy[0]), float(hole_xy[1]))
        self.init_height = float(init_height)
        self.init_yaw_range = (lo, hi)
        self.joint_force = float(joint_force)
        self.ik_damping = float(ik_damping)
        self.peg_mass = float(peg_mass)
        self.workspace = float(workspace)
        self.ft_noise, self.ft_bias = self.dr.ft_noise, self.dr.ft_bias
        self.pose_noise, self.friction_jitter = self.dr.pose_noise, self.dr.friction_jitter
        self.camera_distance = float(camera_distance)

        # Task frame origin (the goal) in world coordinates.
        self.goal_world = (self.hole_xy[0], self.hole_xy[1], self.block_height - self.hole_depth)
        self.z_range = (-0.005, self.hole_depth + self.init_height + 0.06)
        w = self.workspace
        self._set_spaces(((-w, w), (-w, w), self.z_range), torque_arm=self.peg_length)

        self._cid = p.connect(p.DIRECT)
        self._robot = self._peg = self._constraint = -1
        self._block: list[int] = []
        self._limits: tuple[list[float], list[float], list[float]] = ([], [], [])
        self._start_q: list[float] = list(REST_POSE)
        self._grasp_yaw = 0.0
        self._link_to_peg: tuple[Any, Any] = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        self._target_pos = [0.0, 0.0, 0.0]
        self._target_orn = (0.0, 0.0, 0.0, 1.0)
        self._build(0.0, self.friction)

    # ------------------------------------------------------------------ scene
    def _prism(self, poly_xz: list[tuple[float, float]], y_half: float, along_y: bool) -> tuple[list, list]:
        """Vertices and triangle indices of a convex polygon (in x-z) extruded over +-y_half in y."""
        verts = [(x, -y_half, z) for x, z in poly_xz] + [(x, y_half, z) for x, z in poly_xz]
        if along_y:  # swap x and y: the same wall turned 90 degrees about z
            verts = [(y, x, z) for x, y, z in verts]
        n = len(poly_xz)
        idx: list[int] = []
        for k in range(1, n - 1):
            idx += [0, k, k + 1]
            idx += [n, n + k + 1, n + k]
        for k in range(n):
            j = (k + 1) % n
            idx += [k, j, n + j, k, n + j, n + k]
        # Both windings: the mirrored walls would otherwise show their back faces (culled when rendering).
        idx += [v for t in range(0, len(idx), 3) for v in (idx[t], idx[t + 2], idx[t + 1])]
        return [list(v) for v in verts], idx

    def _build_block(self, vis: bool) -> list[int]:
        cid = self._cid
        hx, hy = self.hole_half
        outer = 0.06
        h, c = self.block_height, self.chamfer
        floor = h - self.hole_depth
        bodies = []
        cx, cy = self.hole_xy
        color = [0.55, 0.6, 0.7, 1.0]

        def body(col: int, vis_id: int, pos) -> int:
            return p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis_id,
                                     basePosition=list(pos), physicsClientId=cid)  # fmt: skip

        # Floor of the hole (and of the whole block) from z = 0 to the hole floor.
        half = [outer, outer, 0.5 * floor]
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vid = (
            p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=color, physicsClientId=cid)
            if vis
            else -1
        )
        bodies.append(body(col, vid, (cx, cy, 0.5 * floor)))
        # Four walls from the hole floor to the top, each with its chamfer: the x walls span the full
        # block in y, the y walls fit between them.
        for along_y, inner, span in ((False, hx, outer), (True, hy, hx)):
            for sgn in (-1.0, 1.0):
                poly = [(inner, floor), (outer, floor), (outer, h), (inner + c, h), (inner, h - c)]
                if c == 0:
                    poly = [(inner, floor), (outer, floor), (outer, h), (inner, h)]
                poly = [(sgn * x, z) for x, z in poly]
                if sgn < 0:
                    poly = poly[::-1]
                verts, idx = self._prism(poly, span, along_y)
                col = p.createCollisionShape(p.GEOM_MESH, vertices=verts, physicsClientId=cid)
                vid = (
                    p.createVisualShape(
                        p.GEOM_MESH, vertices=verts, indices=idx, rgbaColor=color, physicsClientId=cid
                    )  # fmt: skip
                    if vis
                    else -1
                )
                bodies.append(body(col, vid, (cx, cy, 0.0)))
        return bodies

    def _build(self, grasp_yaw: float, friction: float) -> None:
        cid = self._cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, 0.0, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step, numSolverIterations=self.solver_iterations, physicsClientId=cid
        )
        vis = self.render_mode == "rgb_array"
        self._robot = p.loadURDF(
            f"{pybullet_data.getDataPath()}/kuka_iiwa/model.urdf", useFixedBase=True, physicsClientId=cid
        )
        lower, upper = [], []
        for j in ARM_JOINTS:
            info = p.getJointInfo(self._robot, j, physicsClientId=cid)
            lower.append(float(info[8]))
            upper.append(float(info[9]))
        self._limits = (lower, upper, [u - lo for lo, u in zip(lower, upper, strict=True)])
        self._limit_arrays = (np.array(lower), np.array(upper))
        self._block = self._build_block(vis)

        ph = (*self.peg_half, 0.5 * self.peg_length)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(ph), physicsClientId=cid)
        vid = (
            p.createVisualShape(
                p.GEOM_BOX, halfExtents=list(ph), rgbaColor=[0.85, 0.5, 0.15, 1.0], physicsClientId=cid
            )  # fmt: skip
            if vis
            else -1
        )
        # The peg frame: centred in the peg, upright and yawed by grasp_yaw when the flange points down.
        sensor = 0.02
        self._grasp_yaw = float(grasp_yaw)
        link_to_peg = ((0.0, 0.0, sensor + ph[2]), _fix_sign(_quat_mul(FLIP, yaw_quat(grasp_yaw))))
        self._link_to_peg = link_to_peg
        start_centre = self._tip_to_world_centre(
            (0.0, 0.0, self.hole_depth + self.init_height), yaw_quat(grasp_yaw)
        )
        self._peg = p.createMultiBody(
            baseMass=self.peg_mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vid,
            basePosition=list(start_centre),
            baseOrientation=list(yaw_quat(grasp_yaw)),
            physicsClientId=cid,
        )
        for b in [self._peg, *self._block]:
            p.changeDynamics(b, -1, lateralFriction=friction, physicsClientId=cid)
        for b in self._block:
            # Convex hulls get an outward collision margin by default, which at sub-millimetre clearance
            # narrows the chamfer's throat below the hole's width; the walls' geometry is exact instead.
            p.changeDynamics(b, -1, collisionMargin=0.0, physicsClientId=cid)
        for link in range(-1, p.getNumJoints(self._robot, physicsClientId=cid)):
            p.setCollisionFilterPair(self._robot, self._peg, link, -1, 0, physicsClientId=cid)

        # Start configuration: the flange above the start pose (the same for every grasp yaw).
        flange_pos, flange_orn = self._flange_for_peg(start_centre, yaw_quat(grasp_yaw))
        q = list(REST_POSE)
        for _ in range(200):
            for j, v in zip(ARM_JOINTS, q, strict=True):
                p.resetJointState(self._robot, j, v, physicsClientId=cid)
            q = self._dls(flange_pos, flange_orn)
        for j, v in zip(ARM_JOINTS, q, strict=True):
            p.resetJointState(self._robot, j, v, physicsClientId=cid)
        self._start_q = q
        p.setJointMotorControlArray(
            self._robot, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=q,
            forces=[self.joint_force] * 7, physicsClientId=cid,
        )  # fmt: skip
        # The sensor: flange -> peg, bounded force (slightly compliant wrist). Child frame: the peg's top.
        self._constraint = p.createConstraint(
            self._robot, FLANGE_LINK, self._peg, -1, p.JOINT_FIXED, [0.0, 0.0, 0.0],
            parentFramePosition=[0.0, 0.0, sensor],
            childFramePosition=[0.0, 0.0, ph[2]],
            parentFrameOrientation=list(link_to_peg[1]),
            childFrameOrientation=[0.0, 0.0, 0.0, 1.0],
            physicsClientId=cid,
        )  # fmt: skip
        p.changeConstraint(self._constraint, maxForce=self.max_force, physicsClientId=cid)
        pos, orn = self._peg_pose()
        self._target_pos = list(pos)
        self._target_orn = orn

    # ------------------------------------------------------------------ kinematics helpers
    def _tip_to_world_centre(self, tip_task, orn) -> tuple[float, float, float]:
        """World position of the peg centre for a tip at tip_task (task frame) with orientation orn."""
        g = self.goal_world
        off, _ = p.multiplyTransforms([0, 0, 0], orn, [0.0, 0.0, 0.5 * self.peg_length], [0, 0, 0, 1])
        return (tip_task[0] + g[0] + off[0], tip_task[1] + g[1] + off[1], tip_task[2] + g[2] + off[2])

    def _flange_for_peg(self, centre_world, orn):
        inv_pos, inv_orn = p.invertTransform(*self._link_to_peg)
        return p.multiplyTransforms(centre_world, orn, inv_pos, inv_orn)

    def _dls(self, pos, orn, gain: float = 1.0) -> list[float]:
        """Joint targets one damped least-squares step towards the flange pose (pos, orn), within limits.

        dq = J^T (J J^T + lambda^2 I)^-1 [gain * position error, gain * rotation-vector error] plus the
        null-space pull towards REST_POSE (shared/envs/ik.py, compiled); "flange" is link 7's
        centre-of-mass frame, the frame that PyBullet's Jacobian and constraint pivots use.
        """
        cid, robot = self._cid, self._robot
        q = [s[0] for s in p.getJointStates(robot, ARM_JOINTS, physicsClientId=cid)]
        ls = p.getLinkState(robot, FLANGE_LINK, computeForwardKinematics=1, physicsClientId=cid)
        cur_pos, cur_orn = ls[0], ls[1]
        e_rot = _quat_rotvec(_quat_mul(orn, (-cur_orn[0], -cur_orn[1], -cur_orn[2], cur_orn[3])))
        err = np.array([pos[0] - cur_pos[0], pos[1] - cur_pos[1], pos[2] - cur_pos[2], *e_rot]) * gain
        j_lin, j_ang = p.calculateJacobian(robot, FLANGE_LINK, _ORIGIN, q, _ZEROS7, _ZEROS7,
                                           physicsClientId=cid)  # fmt: skip
        lower, upper = self._limit_arrays
        jac = np.array(j_lin + j_ang)
        return dls_step(jac, err, np.array(q), _REST, self.ik_damping, 0.05, lower, upper).tolist()

    def _peg_pose(self):
        """(tip position in the task frame, orientation) of the peg."""
        c, orn = p.getBasePositionAndOrientation(self._peg, physicsClientId=self._cid)
        tip, _ = p.multiplyTransforms(c, orn, [0.0, 0.0, -0.5 * self.peg_length], [0, 0, 0, 1])
        g = self.goal_world
        return (tip[0] - g[0], tip[1] - g[1], tip[2] - g[2]), _fix_sign(orn)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        lo, hi = self.init_yaw_range
        yaw = float(rng.uniform(lo, hi)) if hi > lo else lo
        friction = self.dr.new_episode(rng, self.friction)
        self._build(yaw, friction)
        self._ft = [0.0] * 6
        self._steps = 0
        pos, orn = self._peg_pose()
        d = self._distance(pos, orn)
        return self._obs(pos, orn), self._info(d, False, 0.0, False)

    def step(self, action):
        ax, ay, az, wx, wy, wz = check_action(action)
        cid, dt = self._cid, self.time_step
        lin, ang = self.max_vel * dt, self.max_rad * dt
        dq = _rotvec_quat(wx * ang, wy * ang, wz * ang)
        tp, bounds, step_lin = self._target_pos, self._bounds(), (ax * lin, ay * lin, az * lin)
        for _ in range(self.sim_steps_per_action):
            pos, orn = self._peg_pose()
            self._target_orn = advance_target(
                tp, self._target_orn, pos, orn, step_lin, dq, self.leash_pos, self.leash_rad, bounds
            )
            centre = self._tip_to_world_centre(tp, self._target_orn)
            q = self._dls(*self._flange_for_peg(centre, self._target_orn))
            p.setJointMotorControlArray(
                self._robot, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=q,
                forces=[self.joint_force] * 7, physicsClientId=cid,
            )  # fmt: skip
            p.stepSimulation(physicsClientId=cid)

        self._ft, contact_force = self._read_ft()
        pos, orn = self._peg_pose()
        return self._finish_step(pos, orn, contact_force)

    def _read_ft(self) -> tuple[list[float], float]:
        """The environment's wrench on the peg and the summed contact normal force.

        Summed over the peg's contact points with the block: normal force along the block's normal plus
        both friction components (the tests check that sliding in +x reads fx < 0); torques about the
        sensor point (the peg's top face centre), task-frame axes. In this quasi-static, gravity-free scene
        that is the wrench the wrist sensor transmits.
        """
        cid = self._cid
        c, orn = p.getBasePositionAndOrientation(self._peg, physicsClientId=cid)
        s, _ = p.multiplyTransforms(c, orn, [0.0, 0.0, 0.5 * self.peg_length], [0, 0, 0, 1])
        fx = fy = fz = tx = ty = tz = normal = 0.0
        for b in self._block:
            for cp in p.getContactPoints(self._peg, b, physicsClientId=cid):
                pa, n, fn = cp[5], cp[7], cp[9]
                f1, d1, f2, d2 = cp[10], cp[11], cp[12], cp[13]
                # PyBullet's friction directions are those of the force on the other body (B).
                gx = fn * n[0] - f1 * d1[0] - f2 * d2[0]
                gy = fn * n[1] - f1 * d1[1] - f2 * d2[1]
                gz = fn * n[2] - f1 * d1[2] - f2 * d2[2]
                rx, ry, rz = pa[0] - s[0], pa[1] - s[1], pa[2] - s[2]
                fx, fy, fz = fx + gx, fy + gy, fz + gz
                tx, ty, tz = tx + ry * gz - rz * gy, ty + rz * gx - rx * gz, tz + rx * gy - ry * gx
                normal += fn
        return [fx, fy, fz, tx, ty, tz], normal

    def _camera(self):
        g, d = self.goal_world, self.camera_distance
        eye = (g[0] + 0.55 * d, g[1] - 0.75 * d, g[2] + 0.6 * d)
        return eye, (g[0] - 0.08 * d, g[1], g[2] + 0.3 * d)

    # ------------------------------------------------------------------ helpers for tests / scripted
    def peg_pose(self):
        """(tip position in the task frame, quaternion xyzw) of the peg, without observation noise."""
        return self._peg_pose()

    def joint_positions(self) -> list[float]:
        return [p.getJointState(self._robot, j, physicsClientId=self._cid)[0] for j in ARM_JOINTS]

    def joint_limits(self) -> tuple[list[float], list[float]]:
        return self._limits[0], self._limits[1]

    # ------------------------------------------------------------------ internals
    def _distance(self, pos, orn) -> float:
        dp = math.sqrt(pos[0] ** 2 + pos[1] ** 2 + pos[2] ** 2)
        return dp + self.orientation_weight * _yaw_sym_distance(orn)
