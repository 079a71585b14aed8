"""Franka Panda with a rigid pen: model, joint limits, forward kinematics, pen-down IK.

Kinematic truth is the URDF that pybullet_data ships (SPEC 2), extended here with a pen: a
cylinder fixed to the flange (``panda_link8``) whose tip frame ``pen_tip`` sits ``tip_offset``
(0.20 m) beyond the flange along the flange z axis; the fingers are locked closed on it.
The same generated URDF feeds Pinocchio (this module) and pybullet (simulation.py).

* :class:`PandaModel` is immutable: the Pinocchio model, limits and the constant joint
  placements. Mutable scratch (``pin.Data``) lives in :class:`KinematicsScratch`.
* :class:`BatchKinematics` evaluates FK and the tip Jacobian for many configurations at once
  in numpy, from the Pinocchio model's own joint placements (tests check it equals Pinocchio).
  It makes the lock-step batched IK cheap: one numpy call serves a whole batch of drawings.

IK task (5-D): tip position (3) and the pen axis pointing straight down (its x, y components
zero; the rotation about the pen axis is free). Damped least squares
``dq = J^T (J J^T + lambda^2 I)^-1 (-e)`` with a null-space posture bias towards the ready pose,
steps clipped, joints projected into the feasibility limits.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
N_JOINTS = 7

# SPEC 2: the paper's table, used to normalise joints to [0, 1].
PAPER_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0738, -2.8973, -0.0175, -2.8973])
PAPER_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0998, 2.8973, 3.7525, 2.8973])
# Franka datasheet limits (j4 upper -0.0698, lower -3.0718).
DATASHEET_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
DATASHEET_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# Feasibility: the tighter of both (the URDF <limit> tags are wider than either).
FEASIBLE_LOWER = np.maximum(PAPER_LOWER, DATASHEET_LOWER)
FEASIBLE_UPPER = np.minimum(PAPER_UPPER, DATASHEET_UPPER)

PEN_RADIUS = 0.005
PEN_BASE = 0.06  # pen body starts this far below the flange (between the fingers)
FINGER_OPENING = 0.005  # each finger closed on the pen radius
TIP_FRAME = "pen_tip"
FLANGE_FRAME = "panda_link8"


def normalise_joints(q: np.ndarray) -> np.ndarray:
    """Radians -> [0, 1] by the paper's limits (SPEC 3.5)."""
    return (q - PAPER_LOWER) / (PAPER_UPPER - PAPER_LOWER)


def denormalise_joints(x: np.ndarray) -> np.ndarray:
    return PAPER_LOWER + np.asarray(x) * (PAPER_UPPER - PAPER_LOWER)


def panda_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda"


def pen_urdf(tip_offset: float = 0.20) -> Path:
    """Write (once per content) the Panda URDF with the pen; absolute mesh paths."""
    src = (panda_data_dir() / "panda.urdf").read_text()
    src = src.replace("package://meshes/", f"{panda_data_dir()}/meshes/")
    length = tip_offset - PEN_BASE
    pen = f"""
  <link name="pen">
    <inertial><origin xyz="0 0 {PEN_BASE + length / 2}"/><mass value="0.02"/>
      <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-6"/></inertial>
    <visual><origin xyz="0 0 {PEN_BASE + length / 2}"/>
      <geometry><cylinder radius="{PEN_RADIUS}" length="{length}"/></geometry></visual>
    <collision><origin xyz="0 0 {PEN_BASE + length / 2}"/>
      <geometry><cylinder radius="{PEN_RADIUS}" length="{length}"/></geometry></collision>
  </link>
  <joint name="pen_joint" type="fixed">
    <parent link="{FLANGE_FRAME}"/><child link="pen"/><origin rpy="0 0 0" xyz="0 0 0"/>
  </joint>
  <link name="{TIP_FRAME}">
    <inertial><origin xyz="0 0 0"/><mass value="0.001"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/></inertial>
  </link>
  <joint name="pen_tip_joint" type="fixed">
    <parent link="pen"/><child link="{TIP_FRAME}"/><origin rpy="0 0 0" xyz="0 0 {tip_offset}"/>
  </joint>
</robot>"""
    text = src.replace("</robot>", pen, 1)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    out = Path(tempfile.gettempdir()) / "trajectory_lib" / f"panda_pen_{digest}.urdf"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, out)
    return out


@dataclass(frozen=True)
class PandaModel:
    """Immutable Panda + pen model (Pinocchio), limits and constant joint placements."""

    tip_offset: float = 0.20
    urdf_path: Path = field(init=False)
    model: object = field(init=False, repr=False)  # pinocchio.Model (7 DoF, fingers locked)
    tip_frame_id: int = field(init=False)
    # joint i placement in its parent joint frame (rotation, translation), i = 1..7
    joint_R: np.ndarray = field(init=False, repr=False)
    joint_t: np.ndarray = field(init=False, repr=False)
    # tip frame placement in the joint-7 frame
    tip_R: np.ndarray = field(init=False, repr=False)
    tip_t: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        import pinocchio as pin

        urdf = pen_urdf(self.tip_offset)
        full = pin.buildModelFromUrdf(str(urdf))
        lock = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
        q_full = pin.neutral(full)
        for jid in lock:
            q_full[full.joints[jid].idx_q] = FINGER_OPENING
        model = pin.buildReducedModel(full, lock, q_full)
        assert model.nq == N_JOINTS
        for i in range(1, model.njoints):
            assert model.joints[i].shortname() == "JointModelRZ", "Panda joints rotate about z"
        fid = model.getFrameId(TIP_FRAME)
        frame = model.frames[fid]
        assert frame.parentJoint == N_JOINTS
        set_ = object.__setattr__
        set_(self, "urdf_path", urdf)
        set_(self, "model", model)
        set_(self, "tip_frame_id", fid)
        set_(self, "joint_R", np.array([model.jointPlacements[i].rotation for i in range(1, 8)]))
        set_(self, "joint_t", np.array([model.jointPlacements[i].translation for i in range(1, 8)]))
        set_(self, "tip_R", np.array(frame.placement.rotation))
        set_(self, "tip_t", np.array(frame.placement.translation))

    def scratch(self) -> "KinematicsScratch":
        return KinematicsScratch(self)


class KinematicsScratch:
    """Per-worker mutable Pinocchio data: reference FK and frame Jacobians."""

    def __init__(self, robot: PandaModel):
        import pinocchio as pin

        self._pin = pin
        self.robot = robot
        self.data = robot.model.createData()

    def tip_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World position and rotation of the pen tip frame."""
        pin = self._pin
        pin.forwardKinematics(self.robot.model, self.data, np.asarray(q, float))
        M = pin.updateFramePlacement(self.robot.model, self.data, self.robot.tip_frame_id)
        return np.array(M.translation), np.array(M.rotation)

    def frame_placement(self, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        pin = self._pin
        pin.forwardKinematics(self.robot.model, self.data, np.asarray(q, float))
        M = pin.updateFramePlacement(self.robot.model, self.data, self.robot.model.getFrameId(frame))
        return np.array(M.translation), np.array(M.rotation)

    def tip_jacobian(self, q: np.ndarray) -> np.ndarray:
        """6x7 Jacobian of the tip frame, world-aligned (LOCAL_WORLD_ALIGNED): [v; w]."""
        pin = self._pin
        return np.array(pin.computeFrameJacobian(self.robot.model, self.data, np.asarray(q, float),
                                                 self.robot.tip_frame_id, pin.LOCAL_WORLD_ALIGNED))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (length 3), broadcasting; np.cross without its axis juggling."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _rot_z(q: np.ndarray) -> np.ndarray:
    c, s = np.cos(q), np.sin(q)
    R = np.zeros(q.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


class BatchKinematics:
    """Vectorised FK / tip Jacobian over a batch of configurations (B, 7)."""

    def __init__(self, robot: PandaModel):
        self.joint_R, self.joint_t = robot.joint_R, robot.joint_t
        self.tip_R, self.tip_t = robot.tip_R, robot.tip_t

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (B, 7, 3, 3) and origins (B, 7, 3) of joint frames 1..7 (after q)."""
        B = q.shape[0]
        Rs = np.empty((B, N_JOINTS, 3, 3))
        ps = np.empty((B, N_JOINTS, 3))
        Rz = _rot_z(q)
        R = np.broadcast_to(np.eye(3), (B, 3, 3))
        p = np.zeros((B, 3))
        for i in range(N_JOINTS):
            p = p + R @ self.joint_t[i]
            R = (R @ self.joint_R[i]) @ Rz[:, i]
            Rs[:, i], ps[:, i] = R, p
        return Rs, ps

    def tip(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions (B, 3) and rotations (B, 3, 3)."""
        Rs, ps = self.joint_frames(q)
        R7, p7 = Rs[:, -1], ps[:, -1]
        return p7 + R7 @ self.tip_t, R7 @ self.tip_R

    def tip_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip position (B,3), pen axis (B,3) and the 6x7 world Jacobian [v; w] (B,6,7)."""
        Rs, ps = self.joint_frames(q)
        R7, p7 = Rs[:, -1], ps[:, -1]
        tip = p7 + R7 @ self.tip_t
        axis = (R7 @ self.tip_R)[:, :, 2]
        z = Rs[:, :, :, 2]  # joint axes in world (B, 7, 3)
        J = np.empty((q.shape[0], 6, N_JOINTS))
        J[:, :3] = _cross(z, tip[:, None, :] - ps).transpose(0, 2, 1)
        J[:, 3:] = z.transpose(0, 2, 1)
        return tip, axis, J


@dataclass(frozen=True)
class IKSettings:
    tolerance: float = 1e-4  # m, tip position (SPEC 3.2: 0.1 mm)
    axis_tolerance: float = 1e-3  # rad, pen tilt from vertical
    damping: float = 1e-3  # lambda of damped least squares
    max_step: float = 0.2  # rad, per joint per iteration
    posture_gain: float = 0.05  # null-space pull towards the posture per iteration
    max_iterations: int = 100


DOWN = np.array([0.0, 0.0, -1.0])


def solve_ik(kin: BatchKinematics, targets: np.ndarray, q0: np.ndarray, settings: IKSettings,
             posture: np.ndarray = Q_READY, max_iterations: int | None = None,
             lower: np.ndarray = FEASIBLE_LOWER, upper: np.ndarray = FEASIBLE_UPPER
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched 5-D DLS IK. Returns (q (B,7), converged (B,), tip position error (B,))."""
    q = np.clip(np.array(q0, float), lower, upper)
    B = len(q)
    done = np.zeros(B, bool)
    err = np.full(B, np.inf)
    iters = settings.max_iterations if max_iterations is None else max_iterations
    active = np.arange(B)
    lam2 = settings.damping ** 2
    eye5 = np.eye(5)
    for _ in range(iters + 1):
        qa = q[active]
        tip, axis, J6 = kin.tip_and_jacobian(qa)
        e = np.concatenate([tip - targets[active], axis[:, :2]], axis=1)  # (A, 5)
        pos_err = np.linalg.norm(e[:, :3], axis=1)
        tilt = np.arcsin(np.clip(np.linalg.norm(axis[:, :2], axis=1), 0, 1))
        ok = (pos_err <= settings.tolerance) & (tilt <= settings.axis_tolerance) & (axis[:, 2] < 0)
        err[active] = pos_err
        done[active[ok]] = True
        keep = ~ok
        if not keep.any() or _ == iters:
            break
        active, qa, e, J6, axis = active[keep], qa[keep], e[keep], J6[keep], axis[keep]
        # d(axis)/dq_i = w_i x axis; keep its x, y rows.
        Jw = J6[:, 3:]  # (A, 3, 7)
        Ja = _cross(Jw.transpose(0, 2, 1), axis[:, None, :]).transpose(0, 2, 1)[:, :2]
        J = np.concatenate([J6[:, :3], Ja], axis=1)  # (A, 5, 7)
        Jt = J.transpose(0, 2, 1)
        JJt = J @ Jt + lam2 * eye5
        # DLS step -J+ e plus the null-space posture bias (I - J+ J) k (posture - q): one solve
        bias = settings.posture_gain * (posture - qa)
        rhs = np.concatenate([e[:, :, None], J @ bias[:, :, None]], axis=2)  # (A, 5, 2)
        sol = Jt @ np.linalg.solve(JJt, rhs)  # (A, 7, 2)
        dq = -sol[:, :, 0] + (bias - sol[:, :, 1])
        scale = np.maximum(1.0, np.abs(dq).max(axis=1) / settings.max_step)
        q[active] = np.clip(qa + dq / scale[:, None], lower, upper)
    return q, done, err
