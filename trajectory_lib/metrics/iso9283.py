"""ISO 9283:1998 accuracy and repeatability, as the paper applies them (SPEC 7), vectorised numpy.

Conventions. Samples are on axis 0: ``attained`` is (n, ..., 3) positions (or (n, ...) angles)
for a command of shape (..., 3); ``...`` is any batch of poses (steps, paths, tasks). Positions
in metres in, metres out (tables convert to cm). Angles in radians.

Pose characteristics (ISO 9283 clause 7.2, paper eqs. 5-8):

- ``pose_accuracy``: AP_p = || barycentre of the n attained positions - commanded position ||
  (7.2.1, eq. 5);
- ``orientation_accuracy``: AP_a = mean_j(a_j - a_c) per angle (7.2.1, eqs. 6-7; signed);
- ``pose_repeatability``: RP_l = mean(l) + 3 S_l, l_j = || P_j - barycentre ||, S_l the sample
  standard deviation (n - 1) (7.2.2, eq. 8);
- ``orientation_repeatability``: RP_a = 3 S_a (7.2.2, the paper's +-3 S; we report the
  half-width 3 S).

Path characteristics (clause 8.2 / 8.3):

- time-step pairing (the paper's way): the attained pose at step i is paired with the commanded
  pose at step i, and path accuracy / repeatability are the maxima over the steps of the pose
  characteristics (``path_by_time_step``);
- geometric pairing (the standard's way, ``path_geometric``): for each commanded point c_i a
  plane through c_i normal to the commanded path; each attained path's point in that plane is
  its crossing of the plane nearest to c_i (linear between samples, searched within
  ``DEFAULT_WINDOW`` steps of i); AT_p = max_i of the
  distance of the crossings' barycentre from c_i (the barycentre line), RT_p = max_i of
  l̄_i + 3 S_li in that plane. A plane no attained segment crosses pairs by time step
  instead, and the fraction of such pairings is returned (a path that stops short, or a
  tangent that vanishes where the command dwells).

Pen orientation (``pen_tilt_angles``): the rotation about the pen axis is free (the pen is
round) and not scored. The pen axis a (flange -> tip, the z column of the tip frame) is taken
in the canvas frame, where a drawing pen points along -z_canvas; the two tilt angles are
``beta = atan2(a_x, -a_z)`` (tilt in the canvas x-z plane, a rotation about canvas y: "pitch")
and ``gamma = atan2(a_y, -a_z)`` (tilt in the y-z plane, about canvas x: "yaw" in the paper's
Fig. 1 naming). Both are 0 for a pen normal to the canvas.
"""

from __future__ import annotations

import numpy as np

_EPS_TANGENT = 1e-9  # m per step: below this the commanded path dwells (no normal plane)
_EPS_ON_PLANE = 1e-7  # m: rounding (float32) of a point that lies on a plane
DEFAULT_WINDOW = 32  # steps either side searched for a plane crossing (plane_crossings)


def barycentre(attained: np.ndarray) -> np.ndarray:
    """Mean over the samples (axis 0): ISO 9283 7.2.1, x̄ = (1/n) sum x_j."""
    return attained.mean(axis=0)


def norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis (einsum: a trailing axis of 3 is slow for norm())."""
    return np.sqrt(np.einsum("...k,...k->...", v, v))


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def pose_accuracy(attained: np.ndarray, commanded: np.ndarray) -> np.ndarray:
    """AP_p (ISO 9283 7.2.1, paper eq. 5): (n, ..., 3), (..., 3) -> (...)."""
    return norm(barycentre(attained) - commanded)


def orientation_accuracy(attained: np.ndarray, commanded: np.ndarray) -> np.ndarray:
    """AP_a = mean_j (a_j - a_c) (ISO 9283 7.2.1, paper eqs. 6-7), signed: (n, ...), (...) -> (...).

    Differences are wrapped to [-pi, pi) so a tilt either side of +-pi is not a 2 pi error."""
    return _wrap(attained - commanded).mean(axis=0)


def pose_repeatability(attained: np.ndarray) -> np.ndarray:
    """RP_l = l̄ + 3 S_l (ISO 9283 7.2.2, paper eq. 8): (n, ..., 3) -> (...); needs n >= 2."""
    _need_two(attained)
    l = norm(attained - barycentre(attained))
    return l.mean(axis=0) + 3.0 * l.std(axis=0, ddof=1)


def orientation_repeatability(attained: np.ndarray) -> np.ndarray:
    """RP_a = 3 S_a (ISO 9283 7.2.2; the paper's +-3 S_beta, +-3 S_gamma): (n, ...) -> (...)."""
    _need_two(attained)
    centred = _wrap(attained - attained[:1])  # unwrapped around the first sample
    return 3.0 * centred.std(axis=0, ddof=1)


def _need_two(a: np.ndarray) -> None:
    if a.shape[0] < 2:
        raise ValueError(f"repeatability needs at least 2 samples on axis 0, got {a.shape[0]}")


def pen_tilt_angles(pen_axis: np.ndarray, canvas_R_world: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(beta, gamma) in rad of unit pen axes (..., 3) given in the world frame (module docstring)."""
    a = pen_axis if canvas_R_world is None else pen_axis @ np.asarray(canvas_R_world).T
    down = -a[..., 2]
    return np.arctan2(a[..., 0], down), np.arctan2(a[..., 1], down)


def path_by_time_step(attained: np.ndarray, commanded: np.ndarray) -> dict[str, np.ndarray]:
    """Path accuracy and repeatability with time-step pairing (the paper, 4.3): the maxima over
    the steps (axis -2) of AP_p and RP_l. attained (n, ..., L, 3), commanded (..., L, 3) -> (...)."""
    return {"accuracy": pose_accuracy(attained, commanded).max(axis=-1),
            "repeatability": pose_repeatability(attained).max(axis=-1)}


def path_tangents(commanded: np.ndarray) -> np.ndarray:
    """Unit tangents (L, 3) of a polyline by central differences (one-sided at the ends); a step
    where the path dwells takes the tangent of the nearest step that moves (zero if none does)."""
    d = np.gradient(commanded, axis=0)
    norm = np.linalg.norm(d, axis=1)
    moving = np.nonzero(norm > _EPS_TANGENT)[0]
    if len(moving) == 0:
        return np.zeros_like(commanded)
    nearest = moving[np.clip(np.searchsorted(moving, np.arange(len(d))), 0, len(moving) - 1)]
    before = moving[np.clip(np.searchsorted(moving, np.arange(len(d))) - 1, 0, len(moving) - 1)]
    pick = np.where(np.abs(before - np.arange(len(d))) < np.abs(nearest - np.arange(len(d))), before, nearest)
    pick = np.where(norm > _EPS_TANGENT, np.arange(len(d)), pick)
    return d[pick] / norm[pick, None]


def plane_crossings(attained: np.ndarray, commanded: np.ndarray, window: int = DEFAULT_WINDOW
                    ) -> tuple[np.ndarray, np.ndarray]:
    """For each commanded point i, each attained path's crossing of the plane through c_i normal
    to the path that lies nearest to c_i (ISO 9283 8.2). attained (..., n, L, 3), commanded
    (..., L, 3) -> (points (..., n, L, 3), crossed (..., n, L) bool); where ``crossed`` is
    False the point is the attained point of the same step (time-step pairing).

    Only the attained segments within ``window`` steps of i are searched: a drawing crosses
    itself, and the nearest crossing over the whole path would pair a point with another
    stroke that happens to pass near it. 32 of 512 steps tolerates a path running 6 % early
    or late. Cost ~ L x 2 window per path (all L^2 pairs took 0.18 s a command)."""
    L = commanded.shape[-2]
    A = attained.reshape(-1, *attained.shape[-3:])  # (B, n, L, 3)
    C = commanded.reshape(-1, L, 3)
    T = np.stack([path_tangents(c) for c in C])
    idx = np.clip(np.arange(L)[:, None] + np.arange(-window, window + 1)[None, :], 0, L - 1)  # (L, 2W+1)
    points = np.empty_like(A)
    crossed = np.empty(A.shape[:-1], bool)
    n = A.shape[1]
    # (plane i, sample p, window w) -> row p * L + idx[i, w] of a sample's (n L) points
    flat = (np.arange(n)[None, :, None] * L + idx[:, None, :]).ravel()
    shape = (L, n, 2 * window + 1)
    for b in range(len(A)):  # one command at a time: the temporaries stay in cache
        # centred, float32: half the memory traffic; the arithmetic below only picks the segment
        # and its fraction, the point itself is interpolated in float64
        a = (A[b] - C[b].mean(0)).astype(np.float32)
        c = (C[b] - C[b].mean(0)).astype(np.float32)
        # per coordinate: a trailing axis of 3 makes every reduction slow
        u = [a[..., k].ravel()[flat].reshape(shape) - c[:, None, None, k] for k in range(3)]  # a_j - c_i
        Tb = T[b].astype(np.float32)
        s = sum(u[k] * Tb[:, None, None, k] for k in range(3))  # signed distance of a_j from plane i
        s[np.abs(s) < _EPS_ON_PLANE] = 0.0  # a point on the plane (e.g. the path's last) crosses it
        q = sum(u[k] * u[k] for k in range(3))  # |a_j - c_i|^2
        s0, s1 = s[..., :-1], s[..., 1:]
        cross = (s0 * s1 <= 0) & (s0 != s1)
        f = np.where(cross, s0 / np.where(cross, s0 - s1, 1.0), 0.0)
        d = np.diff(a.reshape(n, L, 3), axis=1)
        seg = (d * d).sum(-1)  # (n, L-1) |a_{j+1} - a_j|^2
        seg2 = seg[np.arange(n)[None, :, None], np.minimum(idx[:, None, :-1], L - 2)]
        # on the segment: |(1 - f) u + f v|^2 = (1 - f)|u|^2 + f |v|^2 - f (1 - f)|u - v|^2
        dist2 = np.where(cross, (1 - f) * q[..., :-1] + f * q[..., 1:] - f * (1 - f) * seg2, np.inf)
        k = dist2.argmin(-1)  # (L, n): the nearest crossing within the window
        ok = np.isfinite(np.take_along_axis(dist2, k[..., None], -1)[..., 0]).T  # (n, L)
        j = idx[np.arange(L)[:, None], k].T  # segment start (n, L)
        rows = np.arange(n)[:, None]
        p0, p1 = A[b][rows, j], A[b][rows, np.minimum(j + 1, L - 1)]  # the chosen segment, float64
        s0_64 = ((p0 - C[b]) * T[b]).sum(-1)  # plane i of column i: (n, L)
        s1_64 = ((p1 - C[b]) * T[b]).sum(-1)
        den = s0_64 - s1_64
        fk = np.clip(np.divide(s0_64, den, out=np.zeros_like(den), where=den != 0), 0.0, 1.0)[..., None]
        best = p0 + fk * (p1 - p0)
        points[b] = np.where(ok[..., None], best, A[b])
        crossed[b] = ok
    return points.reshape(attained.shape), crossed.reshape(attained.shape[:-1])


def path_geometric(attained: np.ndarray, commanded: np.ndarray) -> dict[str, np.ndarray]:
    """AT_p and RT_p with the standard's geometric pairing (ISO 9283 8.2, 8.3): attained
    (..., n, L, 3), commanded (..., L, 3) -> {accuracy, repeatability, time_step_fraction} (...)."""
    points, crossed = plane_crossings(attained, commanded)
    points = np.moveaxis(points, -3, 0)  # samples first, as everywhere in this module
    return {"accuracy": pose_accuracy(points, commanded).max(axis=-1),
            "repeatability": pose_repeatability(points).max(axis=-1),
            "time_step_fraction": 1.0 - crossed.mean(axis=(-2, -1))}
