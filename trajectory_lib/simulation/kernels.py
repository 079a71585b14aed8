"""Compiled inner loops of the validators (numba; compiled once, cached on disk next to this file).

They are the certified check's per-point arithmetic: sphere centres, sphere-cover bounds, the
pen's lowest point, and the tip-to-stroke distance both validators use. In numpy these loops
cost ~5 ms a drawing in temporaries and gathers (the check's whole budget); compiled, a few
tenths. Importing this module imports numba (~0.2 s), so callers import it where it is used,
not at module level: processes that never validate never pay for it.

Pure functions of arrays, no state; the tests exercise them through their callers against
pybullet's own distances and positions (tests/integration/test_certified.py) and by identities
(tests/unit/test_kernels.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from trajectory_lib.core import kernel_cache

kernel_cache.use()  # before the first @njit(cache=True): see core/kernel_cache.py


@njit(cache=True)
def sphere_centres(R: np.ndarray, o: np.ndarray, group: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """World centres (n, S, 3) of spheres fixed in group frames: ``o[g] + R[g] @ centre`` for a
    sphere of group ``g`` (R (n, 7, 3, 3), o (n, 7, 3)); a group below 0 is the world frame."""
    n, S = R.shape[0], centre.shape[0]
    out = np.empty((n, S, 3))
    for k in range(n):
        for s in range(S):
            g = group[s]
            for i in range(3):
                if g < 0:
                    out[k, s, i] = centre[s, i]
                else:
                    out[k, s, i] = (o[k, g, i] + R[k, g, i, 0] * centre[s, 0] + R[k, g, i, 1] * centre[s, 1]
                                    + R[k, g, i, 2] * centre[s, 2])
    return out


@njit(cache=True)
def box_distance(x: float, y: float, z: float, box: np.ndarray) -> float:
    """Distance of a point to a box yawed about z; ``box`` = (cx, cy, cz, hx, hy, hz, cos, sin)
    (0 inside)."""
    rx, ry, rz = x - box[0], y - box[1], z - box[2]
    lx = abs(box[6] * rx + box[7] * ry) - box[3]
    ly = abs(box[6] * ry - box[7] * rx) - box[4]
    lz = abs(rz) - box[5]
    lx, ly, lz = max(lx, 0.0), max(ly, 0.0), max(lz, 0.0)
    return np.sqrt(lx * lx + ly * ly + lz * lz)


@njit(cache=True)
def pair_bounds(world_c: np.ndarray, rows: np.ndarray, pairs: np.ndarray, start: np.ndarray, term_a: np.ndarray,
                term_b: np.ndarray, term_box: np.ndarray, term_r: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(len(rows), len(pairs)): per configuration row of ``world_c`` and pair, the smallest gap
    over the pair's terms ``start[p]:start[p + 1]``: sphere ``term_a`` to sphere ``term_b``, or
    to box ``term_box`` when that is >= 0, less the radii ``term_r``."""
    out = np.empty((rows.shape[0], pairs.shape[0]))
    for i in range(rows.shape[0]):
        k = rows[i]
        for j in range(pairs.shape[0]):
            p = pairs[j]
            best = np.inf
            for t in range(start[p], start[p + 1]):
                a = term_a[t]
                ax, ay, az = world_c[k, a, 0], world_c[k, a, 1], world_c[k, a, 2]
                if term_box[t] >= 0:
                    d = box_distance(ax, ay, az, boxes[term_box[t]])
                else:
                    b = term_b[t]
                    dx, dy, dz = ax - world_c[k, b, 0], ay - world_c[k, b, 1], az - world_c[k, b, 2]
                    d = np.sqrt(dx * dx + dy * dy + dz * dz)
                d -= term_r[t]
                if d < best:
                    best = d
            out[i, j] = best
    return out


@njit(cache=True)
def lowest_height(R: np.ndarray, o: np.ndarray, group: int, vertices: np.ndarray) -> np.ndarray:
    """(n,): the lowest world z of ``vertices`` (v, 3) fixed in group frame ``group``."""
    n = R.shape[0]
    out = np.empty(n)
    for k in range(n):
        lo = np.inf
        for v in range(vertices.shape[0]):
            z = (R[k, group, 2, 0] * vertices[v, 0] + R[k, group, 2, 1] * vertices[v, 1]
                 + R[k, group, 2, 2] * vertices[v, 2])
            if z < lo:
                lo = z
        out[k] = o[k, group, 2] + lo
    return out


@njit(cache=True)
def points_polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) to the polyline (m, 3) (a single vertex: to that point)."""
    if poly.shape[0] == 0:
        raise ValueError("points_polyline_distance: an empty polyline")
    out = np.empty(p.shape[0])
    for i in range(p.shape[0]):
        best = np.inf
        for j in range(max(poly.shape[0] - 1, 1)):
            j1 = min(j + 1, poly.shape[0] - 1)
            ab0, ab1, ab2 = poly[j1, 0] - poly[j, 0], poly[j1, 1] - poly[j, 1], poly[j1, 2] - poly[j, 2]
            ap0, ap1, ap2 = p[i, 0] - poly[j, 0], p[i, 1] - poly[j, 1], p[i, 2] - poly[j, 2]
            L2 = ab0 * ab0 + ab1 * ab1 + ab2 * ab2
            t = 0.0
            if L2 > 0:
                t = min(max((ap0 * ab0 + ap1 * ab1 + ap2 * ab2) / L2, 0.0), 1.0)
            d0, d1, d2 = ap0 - t * ab0, ap1 - t * ab1, ap2 - t * ab2
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < best:
                best = d
        out[i] = np.sqrt(best)
    return out
