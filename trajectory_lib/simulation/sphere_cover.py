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
    covers of the hulls: pairs are (link a, other body, link b) with b = -1 for a static box."""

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
        group = np.array([geometry.group[link] for link in owner])
        self.gi, self.fixed = np.maximum(group, 0), np.nonzero(group < 0)[0]  # fixed: world frame
        of = {link: np.nonzero(np.array(owner) == link)[0] for link in shaped}
        tx, ty = world.scene.table_size
        boxes: dict[int, tuple[np.ndarray, np.ndarray, float]] = {
            world.table: (np.array([0.0, 0.0, -0.025]), np.array([tx / 2, ty / 2, 0.025]), 0.0)}
        by_name = {name: (np.asarray(c, float), np.asarray(h, float), float(yaw)) for c, h, yaw, name in world.scene.boxes()}
        boxes |= {body: by_name[name] for body, name in world.bodies.items() if name in by_name}
        box_list, box_ids = list(boxes.values()), {body: i for i, body in enumerate(boxes)}
        sa_all, sb_all, box_all, pid = [], [], [], []
        for p, (a, other, b) in enumerate(pairs):
            if b >= 0:
                sa, sb = (v.ravel() for v in np.meshgrid(of[a], of[b], indexing="ij"))
                sa_all.append(sa), sb_all.append(sb), box_all.append(np.full(sa.size, -1))
            else:
                sa_all.append(of[a]), sb_all.append(of[a]), box_all.append(np.full(len(of[a]), box_ids[other]))
            pid.append(np.full(len(sa_all[-1]), p))
        # one flat list of (sphere, sphere) and (sphere, box) terms, sorted by pair for reduceat
        term_a, term_b, term_box = np.concatenate(sa_all), np.concatenate(sb_all), np.concatenate(box_all)
        self.n_terms, self.start = len(term_a), np.searchsorted(np.concatenate(pid), np.arange(len(pairs)))
        is_box = term_box >= 0
        self.ss_pos, self.sb_pos = np.nonzero(~is_box)[0], np.nonzero(is_box)[0]
        self.ss_a, self.ss_b, self.sb_a = term_a[self.ss_pos], term_b[self.ss_pos], term_a[self.sb_pos]
        box = [box_list[k] for k in term_box[is_box]]
        self.box_centre = np.array([b[0] for b in box]).reshape(-1, 3)
        self.box_half = np.array([b[1] for b in box]).reshape(-1, 3)
        self.box_cos, self.box_sin = np.cos([b[2] for b in box]), np.sin([b[2] for b in box])
        self.term_r = self.radius[term_a] + np.where(is_box, 0.0, self.radius[term_b])

    def bounds(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """(P,): per pair, the smallest gap between its spheres (or spheres and box) with the link
        group frames R (7, 3, 3), o (7, 3)."""
        world_c = np.einsum("sij,sj->si", R[self.gi], self.centre) + o[self.gi]
        world_c[self.fixed] = self.centre[self.fixed]
        d = np.empty(self.n_terms)
        diff = world_c[self.ss_a] - world_c[self.ss_b]
        d[self.ss_pos] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        rel = world_c[self.sb_a] - self.box_centre  # box frame: yaw about z
        local = np.empty_like(rel)
        local[:, 0] = self.box_cos * rel[:, 0] + self.box_sin * rel[:, 1]
        local[:, 1] = self.box_cos * rel[:, 1] - self.box_sin * rel[:, 0]
        local[:, 2] = rel[:, 2]
        out = np.maximum(np.abs(local) - self.box_half, 0.0)
        d[self.sb_pos] = np.sqrt(np.einsum("ij,ij->i", out, out))
        d -= self.term_r
        return np.minimum.reduceat(d, self.start)
