"""How far the Panda's collision geometry can move: the motion bounds of conservative advancement
(Schwarzer, Saha & Latombe 2005, "Adaptive dynamic collision checking for single and multiple
articulated robots in complex environments", IEEE T-RO 21(3), sec. III).

Links are grouped by the arm joint that moves them (``group`` 0..6 for the links carried by
joints 1..7: hand, fingers and pen ride on link 7; -1 for the base and the static scene). Two
bounds on how far the points of group ``b`` move relative to group ``a`` (``a < b``; ``a = -1``
is the world):

* exact between two configurations (:func:`rigid_motion`): with the relative pose
  ``a_T_b = (R, p)`` at both, every point ``x`` within ``rho`` of ``b``'s origin moves by
  ``|dR x + dp| <= |dp| + ||dR||_2 rho``, and ``||dR||_2 = 2 sin(theta / 2) = ||dR||_F / sqrt 2``;
* along a straight joint-space segment (:meth:`RobotGeometry.path_bound`): a point of group ``b``
  moves relative to ``a`` with velocity ``sum_{a<j<=b} qdot_j axis_j x (x - o_j)``, so by at most
  ``sum_{a<j<=b} reach[j, b] |dq_j|``, where ``reach[j, b] = sum_{i=j+1..b} |o_i - o_{i-1}| +
  rho_b`` bounds ``|x - o_j|`` in every configuration (triangle inequality along the chain;
  ``o_i``: origin of joint ``i``, on its axis).

Along a straight joint segment with joint differences ``dq`` (constant joint velocity in the
segment's parameter) a point of group ``k`` accelerates by at most ``2 Omega M_k``, with
``Omega = sum |dq_j|`` and ``M_k = sum_j reach[j, k] |dq_j|``: differentiating the velocity above,
``|d axis_j / du| <= Omega`` and the point's velocity relative to ``o_j`` is at most ``M_k``
(``reach`` falls along the chain). So it leaves the chord between the segment's ends by at most
``Omega M_k / 4`` (linear-interpolation error, ``max |x''| / 8``).

``rho`` is the farthest collision-mesh vertex of a group from its origin plus ``margin`` (Bullet
inflates convex shapes by a collision margin; the measured offset between pybullet's distances
and the meshes' is 1.0 mm). Everything is read from the pybullet world itself, the geometry the
validator queries; tests/integration/test_certified.py checks the bounds against measured
displacements of every vertex.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.simulation.world import PybulletWorld

N_ARM = 7


@dataclass(frozen=True)
class RobotGeometry:
    """What the motion bounds need, read from a pybullet world."""

    group: dict[int, int]  # pybullet link index (-1 = base) -> arm group (-1 = fixed)
    rho: np.ndarray  # (7,) m: farthest point of each group from its origin (+ margin)
    reach: np.ndarray  # (7, 7) m: reach[j, k] bounds |x - o_j| for x on group k (j <= k)
    vertices_local: dict[int, np.ndarray]  # link -> (v, 3) collision vertices in its group's frame (world: -1)
    margin: float  # m, added to every reach for Bullet's collision margin

    @classmethod
    def from_world(cls, world: PybulletWorld, margin: float = 0.005) -> "RobotGeometry":
        pb, cid, body = world.pb, world.client, world.body
        n_links = pb.getNumJoints(body, physicsClientId=cid)
        parent = {j: pb.getJointInfo(body, j, physicsClientId=cid)[16] for j in range(n_links)}
        arm_index = {link: k for k, link in enumerate(world.arm)}  # an arm joint's child link
        group: dict[int, int] = {-1: -1}
        for link in range(n_links):
            up = link
            while up != -1 and up not in arm_index:
                up = parent[up]
            group[link] = arm_index.get(up, -1)
        world.set_joints(np.zeros(N_ARM))  # any configuration: nothing below depends on it
        frames = {k: pb.getLinkState(body, link, physicsClientId=cid)[4:6] for k, link in enumerate(world.arm)}
        origin = np.array([frames[k][0] for k in range(N_ARM)])
        rho = np.zeros(N_ARM)
        local: dict[int, np.ndarray] = {}
        for link in range(-1, n_links):
            count, raw = pb.getMeshData(body, link, physicsClientId=cid)
            shapes = pb.getCollisionShapeData(body, link, physicsClientId=cid)
            if len(shapes) > 1 or (shapes and not count):
                # a primitive (box, sphere, implicit cylinder) or several shapes: no vertex list
                # to bound, and leaving the link out would certify its contacts unseen
                raise ValueError(f"link {link}: {len(shapes)} collision shape(s) without one convex mesh; "
                                 "the certified check bounds single-mesh links only")
            if not count:
                continue
            inertial = np.asarray(raw, float)  # pybullet gives them in the link's inertial frame
            k = group[link]
            world_v = _to_world(pb, cid, body, link, inertial)
            if k < 0:
                local[link] = world_v
                continue
            pos, orn = frames[k]
            world_R_group = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
            local[link] = (world_v - np.asarray(pos)) @ world_R_group
            rho[k] = max(rho[k], float(np.linalg.norm(local[link], axis=1).max()) + margin)
        hop = np.linalg.norm(np.diff(origin, axis=0), axis=1)  # |o_i - o_{i-1}|
        reach = np.zeros((N_ARM, N_ARM))
        for k in range(N_ARM):
            for j in range(k + 1):
                reach[j, k] = hop[j:k].sum() + rho[k]
        return cls(group, rho, reach, local, margin)

    def path_bound(self, dq: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """(n, P): bound on the relative motion of group ``pairs[p, 1]`` w.r.t. ``pairs[p, 0]``
        along the straight segments ``dq`` (n, 7) (joint differences)."""
        a, b = pairs[:, 0], pairs[:, 1]
        j = np.arange(N_ARM)
        weight = np.where((j[None] > a[:, None]) & (j[None] <= b[:, None]), self.reach[:, b].T, 0.0)  # (P, 7)
        return np.abs(dq) @ weight.T


def relative_poses(R: np.ndarray, o: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``a_T_b`` for each group pair at each configuration, flattened for :func:`rigid_motion`:
    rotations (n, P, 9) and positions (n, P, 3), from the group frames R (n, 7, 3, 3), o (n, 7, 3);
    group -1 is the world."""
    n, P = len(R), len(pairs)
    a, b = pairs[:, 0], pairs[:, 1]
    R_rel, p_rel = np.zeros((n, P, 3, 3)), np.zeros((n, P, 3))
    world = (a < 0) & (b >= 0)
    R_rel[:, world], p_rel[:, world] = R[:, b[world]], o[:, b[world]]
    R_rel[:, (a < 0) & (b < 0)] = np.eye(3)
    arm = a >= 0
    RaT = np.swapaxes(R[:, a[arm]], -1, -2)
    R_rel[:, arm] = RaT @ R[:, b[arm]]
    p_rel[:, arm] = (RaT @ (o[:, b[arm]] - o[:, a[arm]])[..., None])[..., 0]
    return R_rel.reshape(n, P, 9), p_rel


def rigid_motion(R_rel: np.ndarray, p_rel: np.ndarray, R_ref: np.ndarray, p_ref: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(|dp|, ||dR||_2), each (n, P): how far each group pair's relative origin moved and how much
    it turned between the reference pose (R_ref (P, 9), p_ref (P, 3)) and each configuration
    (flattened poses of :func:`relative_poses`). A point within ``rho`` of the moving group's
    origin moves by at most ``|dp| + ||dR||_2 rho``; ``||dR||_F^2 = 2 (3 - trace(R_ref^T R))``."""
    dR = np.sqrt(np.maximum(3.0 - np.einsum("npk,pk->np", R_rel, R_ref), 0.0))  # ||dR||_F / sqrt 2
    dp = p_rel - p_ref
    return np.sqrt(np.einsum("npk,npk->np", dp, dp)), dR


def _to_world(pb, cid: int, body: int, link: int, inertial: np.ndarray) -> np.ndarray:
    if link == -1:
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=cid)
    else:
        pos, orn = pb.getLinkState(body, link, physicsClientId=cid)[:2]
    return inertial @ np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3).T + np.asarray(pos)
