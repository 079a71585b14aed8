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
        self.group_fixed = group < 0  # fixed: in the world frame
        self.by_group = {int(g): (np.flatnonzero(group == g), self.centre[group == g].T) for g in np.unique(group[group >= 0])}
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
        # per pair, its own spheres (and box), for bounds of one pair at many configurations
        self.pair_spheres = [(of[a], of[b] if b >= 0 else None, None if b >= 0 else box_ids[other])
                             for a, other, b in pairs]
        self.boxes = box_list

    def bounds(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """(P,): per pair, the smallest gap between its spheres (or spheres and box) with the link
        group frames R (7, 3, 3), o (7, 3)."""
        return self.bounds_at(self.centres(R[None], o[None]))[0]

    def centres(self, R: np.ndarray, o: np.ndarray) -> np.ndarray:
        """World centres (n, S, 3) of every sphere at n configurations (group frames R (n, 7, 3, 3),
        o (n, 7, 3)); one matrix product per group, no gathered rotations."""
        n = len(R)
        world_c = np.empty((n, len(self.centre), 3))
        for g, (idx, local_T) in self.by_group.items():  # (n * 3, 3) @ (3, k): one matrix product
            world_c[:, idx] = np.swapaxes((R[:, g].reshape(n * 3, 3) @ local_T).reshape(n, 3, -1), 1, 2) + o[:, g, None]
        world_c[:, self.group_fixed] = self.centre[self.group_fixed]
        return world_c

    def bounds_at(self, world_c: np.ndarray) -> np.ndarray:
        """(n, P): :meth:`bounds` from sphere centres (n, S, 3) (:meth:`centres`)."""
        d = np.empty((len(world_c), self.n_terms))
        diff = world_c[:, self.ss_a] - world_c[:, self.ss_b]
        d[:, self.ss_pos] = np.sqrt(np.einsum("nij,nij->ni", diff, diff))
        d[:, self.sb_pos] = _box_distance(world_c[:, self.sb_a], self.box_centre, self.box_half, self.box_cos,
                                          self.box_sin)
        d -= self.term_r
        return np.minimum.reduceat(d, self.start, axis=1)

    def pair_bounds(self, p: int, world_c: np.ndarray) -> np.ndarray:
        """(n,): the bound of pair ``p`` alone, from sphere centres (n, S, 3)."""
        sa, sb, box = self.pair_spheres[p]
        ca = world_c[:, sa]
        if sb is None:
            c, h, yaw = self.boxes[box]
            return (_box_distance(ca, c, h, np.cos(yaw), np.sin(yaw)) - self.radius[sa]).min(axis=1)
        diff = ca[:, :, None] - world_c[:, None, sb]
        d = np.sqrt(np.einsum("nabi,nabi->nab", diff, diff)) - self.radius[sa][:, None] - self.radius[sb]
        return d.min(axis=(1, 2))


def _box_distance(p: np.ndarray, centre, half, cos, sin) -> np.ndarray:
    """Distance of points p (..., 3) to boxes yawed about z (outside: Euclidean; inside: 0)."""
    rel = p - centre
    lx = cos * rel[..., 0] + sin * rel[..., 1]
    ly = cos * rel[..., 1] - sin * rel[..., 0]
    ox = np.maximum(np.abs(lx) - half[..., 0], 0.0)
    oy = np.maximum(np.abs(ly) - half[..., 1], 0.0)
    oz = np.maximum(np.abs(rel[..., 2]) - half[..., 2], 0.0)
    return np.sqrt(ox * ox + oy * oy + oz * oz)
