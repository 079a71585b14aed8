"""Franka Panda with a rigid pen: model, joint limits, the generated URDF (SPEC 2).

Kinematic truth is the URDF that pybullet_data ships, extended here with a pen: a cylinder fixed
to the flange (``panda_link8``) whose tip frame ``pen_tip`` sits ``tip_offset`` (0.20 m) beyond
the flange along the flange z axis; the fingers are locked closed on it. The same generated URDF
feeds Pinocchio (here and in kinematics.py) and pybullet (simulation/world.py).

:class:`PandaModel` is immutable: the Pinocchio model, limits and the constant joint placements.
Mutable scratch (``pin.Data``) lives in :class:`KinematicsScratch`.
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


def cache_dir() -> Path:
    """Where generated files (the pen URDF) are kept: ``$TRAJECTORY_CACHE_DIR``, else the user
    cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``), else the temp folder. The folder is named
    ``trajectory-lib``: a folder named like the package (``trajectory_lib``) in the current
    directory would be imported as a namespace package and shadow the installed one."""
    env = os.environ.get("TRAJECTORY_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    out = Path(base) / "trajectory-lib"
    try:
        out.mkdir(parents=True, exist_ok=True)
        return out
    except OSError:
        return Path(tempfile.gettempdir()) / f"trajectory-lib-{os.getuid() if hasattr(os, 'getuid') else 'user'}"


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
    out = cache_dir() / f"panda_pen_{digest}.urdf"
    if not out.exists() or out.read_text() != text:  # never trust a file someone else left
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
