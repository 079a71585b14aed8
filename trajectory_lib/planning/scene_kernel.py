"""Compiled state checks of the planner's sphere model (numba; cached on disk): the rules of
:meth:`trajectory_lib.planning.scene.SphereCollisionModel.violations_numpy`, one state at a time.

Why: the numpy version builds (states, spheres, 3) temporaries per rule; the straight-transit
checks of a batch (~200 states per drawing) spent ~30 % of a batch's planning there (measured).
Same bit codes; arithmetic in another order, so a state within rounding (~1e-16 m) of a
boundary could be judged differently (tests/unit/test_robot.py compares the two).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from trajectory_lib.core import kernel_cache
from trajectory_lib.robot.fk_kernel import frames_one

kernel_cache.use()  # before the first @njit(cache=True): see core/kernel_cache.py


@njit(cache=True)
def violations(q: np.ndarray, joint_R: np.ndarray, joint_t: np.ndarray, centres: np.ndarray, sphere_joint: np.ndarray,
               radii: np.ndarray, env_mask: np.ndarray, pen_mask: np.ndarray, lower: np.ndarray, upper: np.ndarray,
               pad: float, pen_up_clearance: float, pen_radius: float, box_centre: np.ndarray, box_half: np.ndarray,
               box_yaw: np.ndarray, box_is_canvas: np.ndarray, block_a: np.ndarray, block_a_start: np.ndarray,
               block_b: np.ndarray, block_b_start: np.ndarray, block_reach: np.ndarray) -> np.ndarray:
    """Per state of q (B, 7): 0 when valid, else a bit mask: 1 limits, 2 table, 4 box,
    8 clearance, 16 self. Self-collision blocks k: spheres block_a[block_a_start[k]:
    block_a_start[k + 1]] against block_b's, checked only where their centroids are closer
    than block_reach[k]."""
    B, S, K = q.shape[0], centres.shape[0], box_centre.shape[0]
    n = q.shape[1]
    code = np.zeros(B, np.int64)
    Rs = np.empty((n, 3, 3))
    ps = np.empty((n, 3))
    P = np.empty((S, 3))
    for b in range(B):
        c = 0
        for j in range(n):
            if q[b, j] < lower[j] or q[b, j] > upper[j]:
                c |= 1
        frames_one(q[b], joint_R, joint_t, Rs, ps)
        for s in range(S):
            j = sphere_joint[s]
            x, y, z = centres[s, 0], centres[s, 1], centres[s, 2]
            if j == 0:
                P[s, 0], P[s, 1], P[s, 2] = x, y, z
            else:
                R, o = Rs[j - 1], ps[j - 1]
                for r in range(3):
                    P[s, r] = R[r, 0] * x + R[r, 1] * y + R[r, 2] * z + o[r]
            if env_mask[s] and P[s, 2] - radii[s] < pad:
                c |= 2
        for k in range(K):
            cy, sy = np.cos(box_yaw[k]), np.sin(box_yaw[k])
            hx, hy, hz = box_half[k, 0], box_half[k, 1], box_half[k, 2]
            pen_hit, low = False, False
            for s in range(S):
                dx, dy = P[s, 0] - box_centre[k, 0], P[s, 1] - box_centre[k, 1]
                lx, ly, lz = cy * dx + sy * dy, -sy * dx + cy * dy, P[s, 2] - box_centre[k, 2]  # world -> box
                ox, oy, oz = max(abs(lx) - hx, 0.0), max(abs(ly) - hy, 0.0), max(abs(lz) - hz, 0.0)
                hit = ox * ox + oy * oy + oz * oz < (radii[s] + pad) ** 2
                if box_is_canvas[k] and pen_mask[s]:
                    # the pen over the canvas: tip clearance instead of sphere contact
                    if abs(lx) <= hx + pen_radius and abs(ly) <= hy + pen_radius and \
                            lz - hz - pen_radius < pen_up_clearance + pad:
                        low = True
                    pen_hit = pen_hit or hit
                elif hit:
                    c |= 4
            if low:
                c |= 8
            elif pen_hit:
                c |= 4
        for k in range(block_reach.shape[0]):
            a0, a1, b0, b1 = block_a_start[k], block_a_start[k + 1], block_b_start[k], block_b_start[k + 1]
            d2 = 0.0
            for r in range(3):
                ma, mb = 0.0, 0.0
                for i in range(a0, a1):
                    ma += P[block_a[i], r]
                for i in range(b0, b1):
                    mb += P[block_b[i], r]
                d = ma / (a1 - a0) - mb / (b1 - b0)
                d2 += d * d
            if np.sqrt(d2) >= block_reach[k]:
                continue
            for i in range(a0, a1):
                sa = block_a[i]
                for m in range(b0, b1):
                    sb = block_b[m]
                    ex, ey, ez = P[sa, 0] - P[sb, 0], P[sa, 1] - P[sb, 1], P[sa, 2] - P[sb, 2]
                    if ex * ex + ey * ey + ez * ez < (radii[sa] + radii[sb]) ** 2:
                        c |= 16
                        break
                if c & 16:
                    break
            if c & 16:
                break
        code[b] = c
    return code
