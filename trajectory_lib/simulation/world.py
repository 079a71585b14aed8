"""The pybullet world (DIRECT): the Panda + pen, table, canvas and obstacles, and its queries.

Independent of the planner: pybullet's own kinematics and the collision *meshes*, where the
planner uses Pinocchio-derived numpy kinematics and fitted spheres. One :class:`PybulletWorld`
owns one DIRECT client (a context manager): make one per worker process. The pure checks that
judge what the queries return live in ``checks.py``; ``validator.py`` combines both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import FINGER_OPENING, TIP_FRAME, PandaModel
from trajectory_lib.simulation.checks import Violation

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
class Replay:
    tips: np.ndarray  # (n, 3) pybullet's pen-tip positions, world frame
    collision: Violation | None  # the first penetrating contact, if any


class PybulletWorld:
    """One pybullet DIRECT client with the Panda + pen, the table, canvas and obstacles.

    ``penetration_tolerance``: contact distances above ``-tolerance`` are touching, not colliding.
    """

    def __init__(self, robot: PandaModel, scene: SceneConfig, penetration_tolerance: float = 1e-4):
        self.robot, self.scene, self.penetration_tolerance = robot, scene, penetration_tolerance
        self.client: int | None = None

    def __enter__(self) -> "PybulletWorld":
        import pybullet as pb

        self.pb = pb
        cid = self.client = pb.connect(pb.DIRECT)
        flags = pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT
        self.body = pb.loadURDF(str(self.robot.urdf_path), [0, 0, 0], useFixedBase=True, flags=flags,
                                physicsClientId=cid)
        infos = [pb.getJointInfo(self.body, j, physicsClientId=cid)
                 for j in range(pb.getNumJoints(self.body, physicsClientId=cid))]
        self.link_index = {info[12].decode(): j for j, info in enumerate(infos)}
        self.link_index["panda_link0"] = -1
        self.link_name = {v: k for k, v in self.link_index.items()}
        joint_index = {info[1].decode(): j for j, info in enumerate(infos)}
        self.arm = [joint_index[n] for n in ARM_JOINTS]
        for f in ("panda_finger_joint1", "panda_finger_joint2"):
            pb.resetJointState(self.body, joint_index[f], FINGER_OPENING, physicsClientId=cid)
        self.tip_link = self.link_index[TIP_FRAME]
        self.pen_link = self.link_index["pen"]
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
        return self

    def _box(self, centre, half, yaw) -> int:
        pb, cid = self.pb, self.client
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(map(float, half)), physicsClientId=cid)
        return pb.createMultiBody(0, shape, -1, list(map(float, centre)), pb.getQuaternionFromEuler([0, 0, yaw]),
                                  physicsClientId=cid)

    def __exit__(self, *exc) -> None:
        if self.client is not None:
            self.pb.disconnect(physicsClientId=self.client)
            self.client = None

    # ------------------------------------------------------------------ single-state queries
    def set_joints(self, q: np.ndarray) -> None:
        self.pb.resetJointStatesMultiDof(self.body, self.arm, [[float(v)] for v in q], physicsClientId=self.client)

    def tip_position(self, q: np.ndarray) -> np.ndarray:
        return self.link_position(q, TIP_FRAME)

    def link_position(self, q: np.ndarray, link: str) -> np.ndarray:
        self.set_joints(q)
        return np.array(self.pb.getLinkState(self.body, self.link_index[link], computeForwardKinematics=True,
                                             physicsClientId=self.client)[4])

    def contacts(self) -> list[tuple[str, str, float, int]]:
        """Penetrating contacts of the robot at its current state: (robot link, other, distance,
        other body id)."""
        pb, cid = self.pb, self.client
        pb.performCollisionDetection(physicsClientId=cid)
        tol = -self.penetration_tolerance
        return [(*self.contact_names(c), c[8], c[2]) for c in pb.getContactPoints(bodyA=self.body, physicsClientId=cid)
                if c[8] < tol]

    def contact_names(self, c: tuple) -> tuple[str, str]:
        """(robot link, what it touches) of a pybullet contact point."""
        other = self.link_name.get(c[4], str(c[4])) if c[2] == self.body else self.bodies.get(c[2], str(c[2]))
        return self.link_name.get(c[3], str(c[3])), other

    # ------------------------------------------------------------------ whole trajectories
    def replay(self, joints: np.ndarray, pen_down: np.ndarray, check_collisions: bool = True,
               compliant_pen: bool = False) -> Replay:
        """Every state in turn: the tip positions of all, and the first penetrating contact (the
        pen may touch the canvas on pen-down steps). The collision check stops at the first hit;
        the tips are read for every state. ``compliant_pen``: on pen-down steps the pen may touch
        the table too (a spring-loaded holder retracts the pen instead of pushing it through the
        board; the feasibility check bounds how far, ``pen_compliance_mm``)."""
        pb, cid = self.pb, self.client
        n = len(joints)
        body, arm, tip_link, pen_link = self.body, self.arm, self.tip_link, self.pen_link
        free_on_down = [self.canvas, self.table] if compliant_pen else [self.canvas]
        tol = -self.penetration_tolerance
        pen_down = np.asarray(pen_down, bool)
        reset, link_state = pb.resetJointStatesMultiDof, pb.getLinkState
        detect, contact_points = pb.performCollisionDetection, pb.getContactPoints
        # The hot loop, ~25 us a state, almost all of it inside pybullet. The reset updates the
        # link frames, so getLinkState needs no computeForwardKinematics (tested equal). Over each
        # run of pen-down steps the pen-canvas pair is switched off instead of computing and
        # then ignoring its contact.
        Q = joints[:, :, None].tolist()
        tip_rows: list = []
        tips_append = tip_rows.append
        collision: Violation | None = None
        s = 0
        if check_collisions:
            edges = np.flatnonzero(np.diff(pen_down.astype(np.int8))) + 1
            for a, b in zip(np.concatenate([[0], edges]).tolist(), np.concatenate([edges, [n]]).tolist()):
                down = bool(pen_down[a])
                if down:
                    for other in free_on_down:
                        pb.setCollisionFilterPair(body, other, pen_link, -1, 0, physicsClientId=cid)
                try:
                    for s in range(a, b):
                        reset(body, arm, Q[s], physicsClientId=cid)
                        tips_append(link_state(body, tip_link, physicsClientId=cid)[4])
                        detect(physicsClientId=cid)
                        found = contact_points(bodyA=body, physicsClientId=cid)
                        if found and min(c[8] for c in found) < tol:
                            collision = self._collision(found, s)
                            break
                finally:
                    if down:
                        for other in free_on_down:
                            pb.setCollisionFilterPair(body, other, pen_link, -1, 1, physicsClientId=cid)
                if collision:
                    s += 1
                    break
            else:
                s = n
        for q in Q[s:]:  # the rest, for the tip positions only
            reset(body, arm, q, physicsClientId=cid)
            tips_append(link_state(body, tip_link, physicsClientId=cid)[4])
        return Replay(np.array(tip_rows, float).reshape(n, 3), collision)

    def _collision(self, contacts: tuple, step: int) -> Violation:
        c = min(contacts, key=lambda c: c[8])
        link, other = self.contact_names(c)
        reason = "self_collision" if c[2] == self.body else "collision"
        return Violation(reason, step, f"step {step}: {link} with {other} ({c[8] * 1e3:.2f} mm)")
