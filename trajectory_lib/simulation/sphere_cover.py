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


def point_box_distance(points: np.ndarray, centre: np.ndarray, half: np.ndarray, yaw: float) -> np.ndarray:
    """Distance of points (..., 3) to a box yawed about world z (0 inside)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = points - centre
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)
    return np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=-1)
