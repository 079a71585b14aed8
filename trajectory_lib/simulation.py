"""Validation in pybullet (DIRECT): replay every one of the 512 states (SPEC 4).

Independent of the planner: pybullet's own kinematics and the collision *meshes*, where the
planner used Pinocchio-derived numpy kinematics and fitted spheres. Rejection reasons:

* ``joint_limits``: a joint outside the feasibility limits;
* ``joint_step``: consecutive states differ by more than ``max_joint_step`` in a joint;
* ``self_collision`` / ``collision``: robot-robot or robot-scene contact (penetration);
  the pen may touch the canvas only on pen-down steps;
* ``tip_error``: pen-down tip farther than ``max_tip_error`` (1 mm) from the commanded stroke;
* ``pen_up_clearance``: pen-up tip below ``pen_up_clearance`` over the canvas (or the table).

``PybulletSession`` is a context manager owning one DIRECT client: make one per worker.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.robot import FEASIBLE_LOWER, FEASIBLE_UPPER, FINGER_OPENING, TIP_FRAME, PandaModel
from trajectory_lib.scene import SceneConfig

ARM_JOINTS = [f"panda_joint{i}" for i in range(1, 8)]
# Pairs that touch by construction: the pen sits in the hand between the fingers, the
# massless flange has no shape, and the fingers close on the pen.
ALLOWED_SELF_PAIRS = [("panda_link7", "panda_hand"), ("panda_link7", "pen"), ("panda_hand", "pen"),
                      ("panda_leftfinger", "pen"), ("panda_rightfinger", "pen"),
                      ("panda_leftfinger", "panda_rightfinger"), ("panda_hand", "panda_leftfinger"),
                      ("panda_hand", "panda_rightfinger"), ("panda_link6", "panda_hand")]
# Pairs that cannot meet within the feasibility limits, so pybullet need not test them (as the
# MoveIt Setup Assistant's "never in collision" list): none came within 10 cm in 20 000
# uniform random configurations (benchmarks/never_colliding_pairs.py; a test re-samples).
NEVER_COLLIDING_PAIRS = [("panda_link0", "panda_link2"), ("panda_link0", "panda_link3"),
                         ("panda_link1", "panda_link3"), ("panda_link1", "panda_link4"),
                         ("panda_link3", "panda_link6"), ("panda_link3", "panda_link7"),
                         ("panda_link4", "panda_link6"), ("panda_link4", "panda_link7"),
                         ("panda_link6", "panda_leftfinger"), ("panda_link6", "panda_rightfinger"),
                         ("panda_link6", "pen")]


@dataclass(frozen=True)
class ValidationConfig:
    max_tip_error: float = 0.001  # m, pen-down tip to the commanded polyline (SPEC 4)
    max_joint_step: float = 0.25  # rad, between consecutive steps
    pen_up_clearance: float = 0.005  # m
    penetration_tolerance: float = 1e-4  # m, contact distances above -tol are touching, not colliding


@dataclass(frozen=True)
class ValidationResult:
    valid: bool
    reason: str  # "" when valid
    detail: str
    max_tip_error: float  # m over pen-down steps
    min_pen_up_clearance: float  # m
    tip_xyz: np.ndarray  # (n, 3) pybullet's tip positions


class PybulletSession:
    """One pybullet DIRECT client with the Panda + pen, the table, canvas and obstacles."""

    def __init__(self, robot: PandaModel, scene: SceneConfig, config: ValidationConfig):
        self.robot, self.scene, self.config = robot, scene, config
        self._client: int | None = None

    def __enter__(self) -> "PybulletSession":
        import pybullet as pb

        self.pb = pb
        cid = pb.connect(pb.DIRECT)
        self._client = cid
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        self.body = pb.loadURDF(str(self.robot.urdf_path), [0, 0, 0], useFixedBase=True, flags=flags,
                                physicsClientId=cid)
        self.link_index = {pb.getJointInfo(self.body, j, physicsClientId=cid)[12].decode(): j
                           for j in range(pb.getNumJoints(self.body, physicsClientId=cid))}
        self.link_index["panda_link0"] = -1
        self.link_name = {v: k for k, v in self.link_index.items()}
        names = {pb.getJointInfo(self.body, j, physicsClientId=cid)[1].decode(): j
                 for j in range(pb.getNumJoints(self.body, physicsClientId=cid))}
        self.arm = [names[n] for n in ARM_JOINTS]
        for f in ("panda_finger_joint1", "panda_finger_joint2"):
            pb.resetJointState(self.body, names[f], FINGER_OPENING, physicsClientId=cid)
        self.tip_link = self.link_index[TIP_FRAME]
        for a, b in ALLOWED_SELF_PAIRS + NEVER_COLLIDING_PAIRS:
            pb.setCollisionFilterPair(self.body, self.body, self.link_index[a], self.link_index[b], 0,
                                      physicsClientId=cid)
        # table: top at z = 0; the base stands on it
        tx, ty = self.scene.table_size
        self.table = self._box([0, 0, -0.025], [tx / 2, ty / 2, 0.025], 0.0)
        pb.setCollisionFilterPair(self.body, self.table, -1, -1, 0, physicsClientId=cid)
        self.bodies = {self.table: "table"}
        for centre, half, yaw, name in self.scene.boxes():
            self.bodies[self._box(centre, half, yaw)] = name
        self.canvas = next(b for b, n in self.bodies.items() if n == "canvas")
        self.pen_link = self.link_index["pen"]
        return self

    def _box(self, centre, half, yaw) -> int:
        pb, cid = self.pb, self._client
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(map(float, half)), physicsClientId=cid)
        return pb.createMultiBody(0, shape, -1, list(map(float, centre)), pb.getQuaternionFromEuler([0, 0, yaw]),
                                  physicsClientId=cid)

    def __exit__(self, *exc) -> None:
        if self._client is not None:
            self.pb.disconnect(physicsClientId=self._client)
            self._client = None

    def set_joints(self, q: np.ndarray) -> None:
        self.pb.resetJointStatesMultiDof(self.body, self.arm, [[float(v)] for v in q], physicsClientId=self._client)

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        self.set_joints(q)
        return np.array(self.pb.getLinkState(self.body, self.tip_link, computeForwardKinematics=True,
                                             physicsClientId=self._client)[4])

    def link_position(self, q: np.ndarray, link: str) -> np.ndarray:
        self.set_joints(q)
        return np.array(self.pb.getLinkState(self.body, self.link_index[link], computeForwardKinematics=True,
                                             physicsClientId=self._client)[4])

    def contacts(self) -> list[tuple[str, str, float, int]]:
        """Penetrating contacts of the robot: (robot link, other, distance, other body id)."""
        pb, cid = self.pb, self._client
        pb.performCollisionDetection(physicsClientId=cid)
        out = []
        tol = -self.config.penetration_tolerance
        for c in pb.getContactPoints(bodyA=self.body, physicsClientId=cid):
            if c[8] < tol:
                out.append((*self._names(c), c[8], c[2]))
        return out

    def _names(self, c: tuple) -> tuple[str, str]:
        """(robot link, what it touches) of a pybullet contact point."""
        other = self.link_name.get(c[4], str(c[4])) if c[2] == self.body else self.bodies.get(c[2], str(c[2]))
        return self.link_name.get(c[3], str(c[3])), other

    def validate(self, joints: np.ndarray, pen_down: np.ndarray, stroke: np.ndarray,
                 polylines: list[np.ndarray]) -> ValidationResult:
        cfg = self.config
        pb, cid = self.pb, self._client
        n = len(joints)
        reason, detail = "", ""
        out_of_limits = (joints < FEASIBLE_LOWER - 1e-9) | (joints > FEASIBLE_UPPER + 1e-9)
        if out_of_limits.any():
            s, j = np.argwhere(out_of_limits)[0]
            reason, detail = "joint_limits", f"step {s}: joint {j + 1} = {joints[s, j]:.4f} rad"
        steps = np.abs(np.diff(joints, axis=0))
        if not reason and steps.max(initial=0) > cfg.max_joint_step:
            s, j = np.unravel_index(np.argmax(steps), steps.shape)
            reason, detail = "joint_step", f"step {s}->{s + 1}: joint {j + 1} moves {steps[s, j]:.3f} rad"
        surface_z = self.scene.canvas.center_xyz[2]
        body, arm, tip_link, canvas, pen_link = self.body, self.arm, self.tip_link, self.canvas, self.pen_link
        tol = -cfg.penetration_tolerance
        pen_down = np.asarray(pen_down, bool)
        reset, link_state = pb.resetJointStatesMultiDof, pb.getLinkState
        detect, contact_points = pb.performCollisionDetection, pb.getContactPoints
        # The hot loop, ~25 us a state, almost all of it inside pybullet. The reset updates the
        # link frames, so getLinkState needs no computeForwardKinematics (tested equal). The pen
        # may touch the canvas on pen-down steps, so over each run of pen-down steps the
        # pen-canvas pair is switched off instead of computing and then ignoring its contact.
        Q = joints[:, :, None].tolist()
        tip_rows: list = []
        tips_append = tip_rows.append
        s = 0
        if not reason:
            edges = np.flatnonzero(np.diff(pen_down.astype(np.int8))) + 1
            for a, b in zip(np.concatenate([[0], edges]).tolist(), np.concatenate([edges, [n]]).tolist()):
                down = bool(pen_down[a])
                if down:
                    pb.setCollisionFilterPair(body, canvas, pen_link, -1, 0, physicsClientId=cid)
                try:
                    for s in range(a, b):
                        reset(body, arm, Q[s], physicsClientId=cid)
                        tips_append(link_state(body, tip_link, physicsClientId=cid)[4])
                        detect(physicsClientId=cid)
                        found = contact_points(bodyA=body, physicsClientId=cid)
                        if found and min(c[8] for c in found) < tol:
                            reason, detail = self._collision(found, s)
                            break
                finally:
                    if down:
                        pb.setCollisionFilterPair(body, canvas, pen_link, -1, 1, physicsClientId=cid)
                if reason:
                    s += 1
                    break
            else:
                s = n
        for q in Q[s:]:  # the rest, for the tip positions only
            reset(body, arm, q, physicsClientId=cid)
            tips_append(link_state(body, tip_link, physicsClientId=cid)[4])
        tips = np.array(tip_rows, float).reshape(n, 3)
        tip_err = np.zeros(n)
        for k, poly in enumerate(polylines):
            on_k = np.nonzero(pen_down & (stroke == k))[0]
            if len(on_k):
                tip_err[on_k] = points_polyline_distance(tips[on_k], poly)
        max_err = float(tip_err.max(initial=0.0))
        up = ~pen_down
        height = tips[up, 2] - np.where(self._over_canvas(tips[up]), surface_z, 0.0)
        min_clear = float(height.min(initial=np.inf))
        if not reason and max_err > cfg.max_tip_error:
            s = int(np.argmax(tip_err))
            reason, detail = "tip_error", f"step {s}: {tip_err[s] * 1e3:.3f} mm from stroke {stroke[s]}"
        if not reason and min_clear < cfg.pen_up_clearance:
            s = int(np.nonzero(up)[0][np.argmin(height)])
            reason, detail = "pen_up_clearance", f"step {s}: tip {min_clear * 1e3:.2f} mm above the surface"
        return ValidationResult(not reason, reason, detail, max_err, min_clear, tips)

    def _collision(self, contacts: tuple, step: int) -> tuple[str, str]:
        c = min(contacts, key=lambda c: c[8])
        link, other = self._names(c)
        reason = "self_collision" if c[2] == self.body else "collision"
        return reason, f"step {step}: {link} with {other} ({c[8] * 1e3:.2f} mm)"

    def _over_canvas(self, p: np.ndarray) -> np.ndarray:
        c = self.scene.canvas
        cs, sn = np.cos(c.yaw), np.sin(c.yaw)
        d = p[:, :2] - np.array(c.center_xyz[:2])
        local = np.column_stack([cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1]])
        return (np.abs(local) <= c.size / 2).all(axis=1)


def points_polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) to the polyline (m, 3)."""
    if len(poly) == 1:
        return np.linalg.norm(p - poly[0], axis=1)
    a, ab = poly[:-1], np.diff(poly, axis=0)
    L2 = np.einsum("ij,ij->i", ab, ab)
    ap = p[:, None, :] - a[None]  # (n, m-1, 3)
    t = (np.einsum("nmi,mi->nm", ap, ab) / np.where(L2 > 0, L2, 1.0)).clip(0, 1)
    d = ap - t[..., None] * ab[None]
    return np.sqrt(np.einsum("nmi,nmi->nm", d, d).min(axis=1))
