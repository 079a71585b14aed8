"""Compiled forward kinematics of a serial chain of revolute-z joints (numba; cached on disk).

Batched numpy FK spends its time on (B, 3, 3) temporaries: for the ~940 points of a drawing
in the certified check this loop took 0.30 ms, numpy 0.53 ms at best (1.12 ms as first written). Imported where used (numba costs ~0.2 s to import).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from trajectory_lib.core import kernel_cache

kernel_cache.use()  # before the first @njit(cache=True): see core/kernel_cache.py


@njit(cache=True)
def frames_one(q: np.ndarray, joint_R: np.ndarray, joint_t: np.ndarray, Rs: np.ndarray, ps: np.ndarray) -> None:
    """World rotations Rs (J, 3, 3) and origins ps (J, 3) of the joint frames after q (J,):
    frame i = frame i-1 * (joint_t[i], joint_R[i]) * Rz(q_i)."""
    base = np.empty((3, 3))
    for i in range(q.shape[0]):
        A, t = joint_R[i], joint_t[i]
        if i == 0:
            for r in range(3):
                ps[0, r] = t[r]
                for c in range(3):
                    base[r, c] = A[r, c]
        else:
            P = Rs[i - 1]
            for r in range(3):
                ps[i, r] = ps[i - 1, r] + P[r, 0] * t[0] + P[r, 1] * t[1] + P[r, 2] * t[2]
                for c in range(3):
                    base[r, c] = P[r, 0] * A[0, c] + P[r, 1] * A[1, c] + P[r, 2] * A[2, c]
        cq, sq = np.cos(q[i]), np.sin(q[i])
        for r in range(3):  # base @ Rz(q): (c b0 + s b1, c b1 - s b0, b2)
            Rs[i, r, 0] = cq * base[r, 0] + sq * base[r, 1]
            Rs[i, r, 1] = cq * base[r, 1] - sq * base[r, 0]
            Rs[i, r, 2] = base[r, 2]


@njit(cache=True)
def joint_frames(q: np.ndarray, joint_R: np.ndarray, joint_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (B, J, 3, 3) and origins (B, J, 3) of the joint frames after q (B, J)."""
    B, J = q.shape
    Rs = np.empty((B, J, 3, 3))
    ps = np.empty((B, J, 3))
    for b in range(B):
        frames_one(q[b], joint_R, joint_t, Rs[b], ps[b])
    return Rs, ps
