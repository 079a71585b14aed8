"""Spheres that cover a convex hull: cheap lower bounds on distances between collision shapes.

pybullet turns each collision mesh into the convex hull of its vertices. Cut that hull into
``n`` slabs along its principal axis; each slice is a convex polytope whose vertices are the
mesh vertices inside the slab plus the points where hull edges cross the slab's two planes, and
the sphere around those vertices (centre: their bounding-box centre) contains the slice. The
slices' union is the hull, so the spheres cover it: the distance between two hulls is at least
the smallest gap between their spheres (and a hull's distance to a box at least its spheres'),
which numpy evaluates for every pair at once. A slab cut keeps the spheres close to the shape of
a long link (one sphere around a forearm would be 3x its radius).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def sphere_cover(vertices: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(centres (k, 3), radii (k,)) of at most ``n`` spheres covering the convex hull of ``vertices``."""
    from scipy.spatial import ConvexHull

    V = np.asarray(vertices, float)
    hull = ConvexHull(V)
    edges = np.unique(np.sort(np.vstack([hull.simplices[:, [0, 1]], hull.simplices[:, [1, 2]],
                                         hull.simplices[:, [0, 2]]]), axis=1), axis=0)
    axis = np.linalg.svd(V - V.mean(axis=0), full_matrices=False)[2][0]
    t = V @ axis
    cuts = np.linspace(t.min(), t.max(), n + 1)
    centres, radii = [], []
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        pts = [V[(t >= lo) & (t <= hi)]]
        for plane in (lo, hi):  # hull edges crossing the plane
            a, b = t[edges[:, 0]], t[edges[:, 1]]
            cross = (a - plane) * (b - plane) < 0
            f = (plane - a[cross]) / (b[cross] - a[cross])
            pts.append(V[edges[cross, 0]] + f[:, None] * (V[edges[cross, 1]] - V[edges[cross, 0]]))
        P = np.vstack(pts)
        if not len(P):
            continue
        c = (P.min(axis=0) + P.max(axis=0)) / 2
        centres.append(c)
        radii.append(float(np.linalg.norm(P - c, axis=1).max()))
    return np.array(centres), np.array(radii)


class PairSphereBounds:
    """Lower bounds on the distance of every collision pair at a configuration, from the sphere
    covers of the hulls: pairs are (link a, other body, link b) with b = -1 for a static box.
    The loops are compiled (``kernels.py``)."""

    def __init__(self, world: Any, geometry: Any, pairs: list[tuple[int, int, int]], spheres_per_link: int):
        shaped = sorted(geometry.vertices_local)
        centres, radii, owner = [], [], []
        for link in shaped:
            c, r = sphere_cover(geometry.vertices_local[link], 2 * spheres_per_link if link == world.pen_link
                                else spheres_per_link)
            centres.append(c)
            radii.append(r)
            owner += [link] * len(c)
        self.centre, self.radius = np.vstack(centres), np.concatenate(radii)
        self.group = np.array([geometry.group[link] for link in owner], dtype=np.int64)  # -1: world frame
        of = {link: np.nonzero(np.array(owner) == link)[0] for link in shaped}
        tx, ty = world.scene.table_size
        boxes: dict[int, tuple] = {world.table: ((0.0, 0.0, -0.025), (tx / 2, ty / 2, 0.025), 0.0)}
        by_name = {name: (c, h, yaw) for c, h, yaw, name in world.scene.boxes()}
        boxes |= {body: by_name[name] for body, name in world.bodies.items() if name in by_name}
        box_ids = {body: i for i, body in enumerate(boxes)}
        # (cx, cy, cz, hx, hy, hz, cos yaw, sin yaw) per box
        self.boxes = np.array([[*map(float, c), *map(float, h), np.cos(yaw), np.sin(yaw)] for c, h, yaw in boxes.values()])
        term_a, term_b, term_box, start = [], [], [], [0]
        for a, other, b in pairs:  # every (sphere, sphere) or (sphere, box) term of each pair, by pair
            sa, sb = (v.ravel() for v in np.meshgrid(of[a], of[b] if b >= 0 else [-1], indexing="ij"))
            term_a.append(sa), term_b.append(sb), term_box.append(np.full(sa.size, -1 if b >= 0 else box_ids[other]))
            start.append(start[-1] + sa.size)
        self.term_a, self.term_b, self.term_box = (np.concatenate(t).astype(np.int64) for t in (term_a, term_b, term_box))
        self.term_r = self.radius[self.term_a] + np.where(self.term_box >= 0, 0.0, self.radius[self.term_b])
        self.start = np.array(start, dtype=np.int64)
        self.n_terms, self.all_pairs = len(self.term_a), np.arange(len(pairs), dtype=np.int64)

    def bounds(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """(P,): per pair, the smallest gap between its spheres (or spheres and box) with the link
        group frames R (7, 3, 3), o (7, 3)."""
        return self.bounds_at(self.centres(R[None], o[None]), np.zeros(1, np.int64))[0]

    def centres(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """World centres (n, S, 3) of every sphere at n configurations (group frames R (n, 7, 3, 3),
        o (n, 7, 3))."""
        from trajectory_lib.simulation import kernels

        return kernels.sphere_centres(R, o, self.group, self.centre)

    def bounds_at(self, world_c: np.ndarray, rows: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
        """(len(rows), len(pairs)): the bounds of ``pairs`` (default: all) at the configurations
        ``rows`` of the sphere centres ``world_c`` (:meth:`centres`)."""
        from trajectory_lib.simulation import kernels

        return kernels.pair_bounds(world_c, np.asarray(rows, np.int64), self.all_pairs if pairs is None else pairs,
                                   self.start, self.term_a, self.term_b, self.term_box, self.term_r, self.boxes)
