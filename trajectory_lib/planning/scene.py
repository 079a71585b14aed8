"""The scene (table, canvas, static obstacles) and the planner's collision model.

The planner checks states with a *sphere model* of the robot, compiled (scene_kernel.py) and
batched over many configurations: spheres fitted to the collision meshes of pybullet_data's Panda (k-means on
the mesh vertices, radius = farthest member) plus spheres along the pen. It is deliberately
a different model from the validator's (pybullet with the meshes themselves), so validation
is a second opinion and not the same code run twice.

State validity (pen-up semantics, used for every transit state):
* every sphere (but the base's) above the table top, padded;
* no sphere inside the canvas board or an obstacle box, padded;
* the pen tip at least ``pen_up_clearance`` above the canvas surface over the canvas;
* no self-collision between the distal group (forearm, hand, fingers, pen) and the
  proximal group (base, shoulder, upper arm);
* joints inside the feasibility limits.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PEN_BASE, PEN_RADIUS, PandaModel, panda_data_dir
from trajectory_lib.robot.kinematics import BatchKinematics


@dataclass(frozen=True)
class BoxObstacle:
    center: tuple[float, float, float]  # world, m
    size: tuple[float, float, float]  # full extents, m
    yaw: float = 0.0  # about world z, rad


@dataclass(frozen=True)
class SceneConfig:
    canvas: CanvasConfig = field(default_factory=CanvasConfig)
    obstacles: tuple[BoxObstacle, ...] = ()
    table_size: tuple[float, float] = (2.0, 2.0)  # table top at z = 0, centred at the base
    pen_up_clearance: float = 0.005  # m, pen-up tip height above the canvas (SPEC 4)
    planner_padding: float = 0.01  # m, the planner keeps this much more than the validator

    @classmethod
    def from_dict(cls, canvas: CanvasConfig, scene: dict) -> "SceneConfig":
        obstacles = tuple(BoxObstacle(center=tuple(o["center"]), size=tuple(o["size"]), yaw=o.get("yaw", 0.0))
                          for o in scene.get("obstacles", []) or [])
        return cls(canvas=canvas, obstacles=obstacles,
                   pen_up_clearance=scene.get("pen_up_clearance", 0.005),
                   planner_padding=scene.get("planner_padding", 0.01))

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray, float, str]]:
        """(centre, half extents, yaw, name) of the canvas board and every obstacle."""
        c = self.canvas
        board_centre = np.array([c.center_xyz[0], c.center_xyz[1], c.center_xyz[2] - c.thickness / 2])
        out = [(board_centre, np.array([c.size / 2, c.size / 2, c.thickness / 2]), c.yaw, "canvas")]
        for i, o in enumerate(self.obstacles):
            out.append((np.array(o.center, float), np.array(o.size, float) / 2, o.yaw, f"obstacle{i}"))
        return out


# link name -> (mesh file, parent joint index 0..7 in the reduced model, frame name in the URDF)
_LINKS = [("link0", "link0", 0), ("link1", "link1", 1), ("link2", "link2", 2), ("link3", "link3", 3),
          ("link4", "link4", 4), ("link5", "link5", 5), ("link6", "link6", 6), ("link7", "link7", 7),
          ("hand", "hand", 7), ("leftfinger", "finger", 7), ("rightfinger", "finger", 7)]
_PROXIMAL = {"link0", "link1", "link2"}
_DISTAL = {"link5", "link6", "link7", "hand", "leftfinger", "rightfinger", "pen"}
_ON_TABLE = {"link0", "link1"}  # the base stands on the table


def _obj_vertices(name: str) -> np.ndarray:
    path = panda_data_dir() / "meshes" / "collision" / f"{name}.obj"
    return np.array([[float(v) for v in line.split()[1:4]] for line in path.read_text().splitlines()
                     if line.startswith("v ")])


@lru_cache(maxsize=None)
def fit_spheres(mesh: str, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """k spheres covering a mesh's vertices: deterministic k-means, radius = farthest member."""
    V = _obj_vertices(mesh)
    centres = [V.mean(axis=0)]
    for _ in range(k - 1):  # farthest-point initialisation
        d = np.min(np.linalg.norm(V[:, None] - np.array(centres)[None], axis=2), axis=1)
        centres.append(V[np.argmax(d)])
    C = np.array(centres)
    for _ in range(30):
        lab = np.argmin(np.linalg.norm(V[:, None] - C[None], axis=2), axis=1)
        C = np.array([V[lab == j].mean(axis=0) if (lab == j).any() else C[j] for j in range(k)])
    lab = np.argmin(np.linalg.norm(V[:, None] - C[None], axis=2), axis=1)
    R = np.array([np.linalg.norm(V[lab == j] - C[j], axis=1).max() if (lab == j).any() else 0.0 for j in range(k)])
    keep = R > 0
    return C[keep], R[keep]


class SphereCollisionModel:
    """Batched validity checks for the planner (see the module docstring)."""

    def __init__(self, robot: PandaModel, scene: SceneConfig):
        import pinocchio as pin

        self.kin = BatchKinematics(robot)
        self.scene = scene
        model = robot.model
        centres, radii, joints, groups = [], [], [], []
        for frame, mesh, joint in _LINKS:
            C, R = fit_spheres(mesh)
            if joint == 7 and frame != "link7":
                # express in the joint-7 frame through the URDF frame placement
                M = model.frames[model.getFrameId(f"panda_{frame}")].placement
                C = C @ np.array(M.rotation).T + np.array(M.translation)
            centres.append(C)
            radii.append(R)
            joints += [joint] * len(C)
            groups += [frame] * len(C)
        # pen: spheres along the flange z axis from PEN_BASE to the tip
        flange = model.frames[model.getFrameId("panda_link8")].placement
        # spheres 2 radii apart: the planner padding covers the waist between them
        n_pen = int(np.ceil((robot.tip_offset - PEN_BASE) / (2 * PEN_RADIUS))) + 1
        z = np.linspace(PEN_BASE, robot.tip_offset - PEN_RADIUS, n_pen)
        pen_local = np.column_stack([np.zeros(n_pen), np.zeros(n_pen), z])
        centres.append(pen_local @ np.array(flange.rotation).T + np.array(flange.translation))
        radii.append(np.full(n_pen, PEN_RADIUS))
        joints += [7] * n_pen
        groups += ["pen"] * n_pen
        self.centres = np.vstack(centres)
        self.radii = np.concatenate(radii)
        self.joint = np.array(joints)
        self.group = np.array(groups)
        self._by_joint = [np.nonzero(self.joint == j)[0] for j in range(8)]
        self.env_mask = ~np.isin(self.group, list(_ON_TABLE))
        self.pen_mask = self.group == "pen"
        # self-collision, proximal vs distal groups: a bounding-sphere test per group pair, then
        # sphere pairs only for the states where that pair's bounds overlap (most do not).
        self._self_blocks = []
        for gp in sorted(_PROXIMAL):
            for gd in sorted(_DISTAL):
                ia, ib = np.nonzero(self.group == gp)[0], np.nonzero(self.group == gd)[0]
                reach = sum(float((np.linalg.norm(self.centres[i] - self.centres[i].mean(axis=0), axis=1)
                                   + self.radii[i]).max()) for i in (ia, ib))
                r2 = (self.radii[ia][:, None] + self.radii[ib][None]) ** 2
                self._self_blocks.append((ia, ib, reach, r2))
        self.boxes = scene.boxes()
        # the same model as flat arrays, for the compiled checks (planning/scene_kernel.py)
        blocks_a, blocks_b = [ia for ia, *_ in self._self_blocks], [ib for _, ib, *_ in self._self_blocks]
        # (C-ordered and writable, as trajectory_lib/compiled.py readies the kernel)
        c = np.ascontiguousarray
        self._kernel_args = (
            c(robot.joint_R), c(robot.joint_t), self.centres, self.joint.astype(np.int64), self.radii, self.env_mask,
            self.pen_mask, c(FEASIBLE_LOWER), c(FEASIBLE_UPPER), float(scene.planner_padding),
            float(scene.pen_up_clearance), float(PEN_RADIUS),
            np.array([b[0] for b in self.boxes]).reshape(-1, 3), np.array([b[1] for b in self.boxes]).reshape(-1, 3),
            np.array([b[2] for b in self.boxes], float), np.array([b[3] == "canvas" for b in self.boxes]),
            np.concatenate(blocks_a).astype(np.int64), _offsets(blocks_a),
            np.concatenate(blocks_b).astype(np.int64), _offsets(blocks_b),
            np.array([reach for _, _, reach, _ in self._self_blocks]))
        del pin

    def sphere_centres(self, q: np.ndarray) -> np.ndarray:
        """World centres (B, S, 3)."""
        Rs, ps = self.kin.joint_frames(q)
        out = np.empty((len(q), len(self.centres), 3))
        out[:, self._by_joint[0]] = self.centres[self._by_joint[0]]
        B = len(q)
        for j in range(1, 8):  # (B * 3, 3) @ (3, k): one matrix product per joint, not B small ones
            idx = self._by_joint[j]
            local = (Rs[:, j - 1].reshape(B * 3, 3) @ self.centres[idx].T).reshape(B, 3, -1)
            out[:, idx] = local.transpose(0, 2, 1) + ps[:, j - 1, None, :]
        return out

    CHUNK = 1024  # states per pass: larger batches fall out of cache (measured ~1.5x slower at 24k)

    def violations(self, q: np.ndarray) -> np.ndarray:
        """Per state, 0 when valid, else a bit mask: 1 limits, 2 table, 4 box, 8 clearance, 16 self
        (compiled: planning/scene_kernel.py)."""
        from trajectory_lib.planning import scene_kernel

        return scene_kernel.violations(np.ascontiguousarray(np.atleast_2d(q), float), *self._kernel_args)

    def violations_numpy(self, q: np.ndarray) -> np.ndarray:
        """:meth:`violations` vectorised in numpy over the states: the compiled check's reference in tests."""
        q = np.atleast_2d(q)
        if len(q) > self.CHUNK:
            return np.concatenate([self._violations(q[s:s + self.CHUNK]) for s in range(0, len(q), self.CHUNK)])
        return self._violations(q)

    def _violations(self, q: np.ndarray) -> np.ndarray:
        pad = self.scene.planner_padding
        code = np.zeros(len(q), np.int64)
        code |= np.where(((q < FEASIBLE_LOWER) | (q > FEASIBLE_UPPER)).any(axis=1), 1, 0)
        P = self.sphere_centres(q)
        env = P[:, self.env_mask]
        r_env = self.radii[self.env_mask]
        code |= np.where((env[..., 2] - r_env < pad).any(axis=1), 2, 0)
        for centre, half, yaw, name in self.boxes:
            local = _to_box(P, centre, yaw)
            out = np.maximum(np.abs(local) - half, 0.0)
            hit = np.einsum("bsi,bsi->bs", out, out) < (self.radii + pad) ** 2
            if name == "canvas":
                # the pen over the canvas: tip clearance instead of sphere contact
                pen = hit[:, self.pen_mask]
                hit = hit[:, ~self.pen_mask]
                pen_local = local[:, self.pen_mask]
                inside_xy = (np.abs(pen_local[..., :2]) <= half[:2] + PEN_RADIUS).all(axis=2)
                height = pen_local[..., 2] - half[2] - PEN_RADIUS  # lowest point above the surface
                low = inside_xy & (height < self.scene.pen_up_clearance + pad)
                code |= np.where(low.any(axis=1), 8, 0)
                code |= np.where(pen.any(axis=1) & ~low.any(axis=1), 4, 0)
            code |= np.where(hit.any(axis=1), 4, 0)
        # self-collision: per group pair, bounds first (centroid = mean of the group's centres)
        for ia, ib, reach, r2 in self._self_blocks:
            Pa, Pb = P[:, ia], P[:, ib]
            near = np.nonzero(np.linalg.norm(Pa.mean(axis=1) - Pb.mean(axis=1), axis=1) < reach)[0]
            if len(near):
                d = Pa[near][:, :, None, :] - Pb[near][:, None, :, :]
                hit = (np.einsum("nabi,nabi->nab", d, d) < r2).any(axis=(1, 2))
                code[near[hit]] |= 16
        return code

    def valid(self, q: np.ndarray) -> np.ndarray:
        return self.violations(q) == 0


def _offsets(parts: list[np.ndarray]) -> np.ndarray:
    """Where each part starts in their concatenation, and the total: (len(parts) + 1,)."""
    return np.cumsum([0] + [len(x) for x in parts]).astype(np.int64)


def _to_box(P: np.ndarray, centre: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R_T = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box
    return (P - centre) @ R_T.T
