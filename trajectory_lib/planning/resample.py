"""Segment-aware resampling of a drawing to N_max = 512 steps (SPEC 3.4).

Step layout of one drawing with S strokes::

    ready | transit 0 interior | hover 0 | approach 0 | stroke 0 samples | retreat 0 | lift 0
          | transit 1 interior | ... | lift S-1 | transit S interior | ready

Every stroke keeps both end points and at least 2 pen-down samples (a dot: two identical
ones); transits get at least as many interior samples as keep their joint steps under the
bound. The rest of the budget goes to strokes, transits and the vertical pen moves by length
(strokes and vertical moves in metres, transits in radians times ``transit_metres_per_rad``),
by largest remainder. The vertical moves are the pen's descent from the hover point (the lift
height above the stroke's start) to a floor height above the surface (*approach*), and its
rise from that floor above the stroke's end to the lift point (*retreat*); the last step onto
the surface and the first off it are floor-high. With ``vertical_floor`` None (the default)
they get no samples: the pen drops the whole lift height in one step (docs/experiments.md,
point 15, for what spreading them does to a model's errors). Stroke samples lie
on the commanded polyline: the original vertices first (corners are not cut), then evenly
spaced points along its edges; when there are more vertices than samples, the vertices that
matter most (Ramer-Douglas-Peucker order) are kept.
"""

from __future__ import annotations

import numpy as np

N_MAX = 512


class ResampleError(ValueError):
    pass


def largest_remainder(weights: np.ndarray, total: int) -> np.ndarray:
    if total <= 0 or len(weights) == 0:
        return np.zeros(len(weights), int)
    w = np.asarray(weights, float)
    if w.sum() <= 0:
        w = np.ones_like(w)
    share = w / w.sum() * total
    base = np.floor(share).astype(int)
    rest = total - base.sum()
    order = np.argsort(-(share - base), kind="stable")
    base[order[:rest]] += 1
    return base


def allocate(stroke_lengths: np.ndarray, transit_lengths: np.ndarray, transit_min_interior: np.ndarray,
             n_max: int = N_MAX, transit_metres_per_rad: float = 0.30, vertical_length: float | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples per stroke (>= 2), interior samples per transit (>= its minimum) and samples per
    vertical move, (S, 2): each stroke's approach and retreat, ``vertical_length`` metres each
    (None: no vertical samples)."""
    S = len(stroke_lengths)
    assert len(transit_lengths) == S + 1 == len(transit_min_interior)
    fixed = 2 + 2 * S  # ready twice, hover and lift per stroke
    n_stroke = np.full(S, 2)
    n_transit = np.asarray(transit_min_interior, int).copy()
    free = n_max - fixed - n_stroke.sum() - n_transit.sum()
    if free < 0:
        raise ResampleError(f"{S} strokes need {n_max - free} steps, more than {n_max}")
    vertical = np.zeros(0) if vertical_length is None else np.full(2 * S, vertical_length)
    weights = np.concatenate([np.asarray(stroke_lengths, float),
                              np.asarray(transit_lengths, float) * transit_metres_per_rad, vertical])
    extra = largest_remainder(weights, free)
    n_stroke += extra[:S]
    n_transit += extra[S:2 * S + 1]
    n_vertical = extra[2 * S + 1:].reshape(S, 2) if len(vertical) else np.zeros((S, 2), int)
    assert fixed + n_stroke.sum() + n_transit.sum() + n_vertical.sum() == n_max
    return n_stroke, n_transit, n_vertical


def vertical_fractions(n: int, lift_height: float, floor: float, descending: bool) -> np.ndarray:
    """Where the n samples of a vertical move lie, as fractions of the way from the stroke's end
    point on the surface (0) to its lift-height point (1): heights evenly spaced between the lift
    height and the floor, the floor included, the lift height not (it is the hover or lift step).
    Descending (approach): lift - (lift - floor) j / n, j = 1..n; rising (retreat): the reverse."""
    if n <= 0:
        return np.zeros(0)
    heights = lift_height - (lift_height - floor) * np.arange(1, n + 1) / n
    return (heights if descending else heights[::-1]) / lift_height


def rdp_order(points: np.ndarray) -> np.ndarray:
    """Indices of a polyline's vertices in order of importance: ends first, then greedy
    farthest-from-the-current-simplification insertion (the order RDP would add them)."""
    n = len(points)
    if n <= 2:
        return np.arange(n)
    order = [0, n - 1]
    chosen = np.zeros(n, bool)
    chosen[[0, n - 1]] = True
    dist = _seg_dists(points, 0, n - 1)
    while len(order) < n:
        k = int(np.argmax(np.where(chosen, -1.0, dist)))
        order.append(k)
        chosen[k] = True
        idx = np.nonzero(chosen)[0]
        pos = np.searchsorted(idx, k)
        lo, hi = idx[pos - 1], idx[pos + 1]
        dist[lo:k + 1] = _seg_dists(points, lo, k)
        dist[k:hi + 1] = _seg_dists(points, k, hi)
    return np.array(order)


def _seg_dists(points: np.ndarray, i: int, j: int) -> np.ndarray:
    a, b = points[i], points[j]
    ab = b - a
    p = points[i:j + 1] - a
    L2 = float(ab @ ab)
    t = np.zeros(len(p)) if L2 == 0 else np.clip(p @ ab / L2, 0, 1)
    return np.linalg.norm(p - t[:, None] * ab, axis=1)


def sample_stroke(vertices: np.ndarray, n: int) -> np.ndarray:
    """n >= 2 samples on the polyline through ``vertices`` (its end points included)."""
    V = len(vertices)
    if n < 2:
        raise ResampleError("a stroke needs at least 2 samples")
    if n <= V:
        keep = np.sort(rdp_order(vertices)[:n])
        return vertices[keep]
    edges = np.diff(vertices, axis=0)
    lengths = np.linalg.norm(edges, axis=1)
    extra = largest_remainder(lengths if lengths.sum() > 0 else np.ones(len(lengths)), n - V)
    out = [vertices[:1]]
    for e, (a, k) in enumerate(zip(vertices[:-1], extra)):
        t = np.arange(1, k + 2) / (k + 1)  # k interior points, then the next vertex
        out.append(a + t[:, None] * edges[e])
    return np.vstack(out)


def sample_path(path: np.ndarray, n_interior: int) -> np.ndarray:
    """n_interior states strictly inside a joint path, evenly spaced by joint arc length."""
    if n_interior <= 0:
        return np.zeros((0, path.shape[1]))
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return np.repeat(path[:1], n_interior, axis=0)
    targets = s[-1] * np.arange(1, n_interior + 1) / (n_interior + 1)
    return np.column_stack([np.interp(targets, s, path[:, j]) for j in range(path.shape[1])])


def path_max_norm_length(path: np.ndarray) -> float:
    return float(np.abs(np.diff(path, axis=0)).max(axis=1).sum()) if len(path) > 1 else 0.0
