"""Compiled pen-down IK (numba; cached on disk): the damped least squares of
:func:`trajectory_lib.robot.kinematics.solve_ik_numpy`, one configuration at a time.

Why: the numpy solver's cost is per call, not per configuration (~30 array operations per
iteration), and the stroke chains call it once per sample step for the whole batch in lock-step:
~160 ms of a batch's planning whatever its size (measured), which made cutting batches into
pieces expensive. Here a chain is solved sample after sample inside one call, and each
configuration iterates only as long as it needs.

Same task, update and stopping rule as the numpy solver (its module docstring); the 5x5 system
``(J J^T + lambda^2 I) x = r`` is solved by Cholesky (it is symmetric positive definite), so
results agree with numpy's LU to rounding, not bit for bit (tests/unit/test_robot.py).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from trajectory_lib.core import kernel_cache
from trajectory_lib.robot.fk_kernel import frames_one

kernel_cache.use()  # before the first @njit(cache=True): see core/kernel_cache.py


@njit(cache=True)
def _solve_one(q: np.ndarray, target: np.ndarray, iters: int, joint_R: np.ndarray, joint_t: np.ndarray,
               tip_R: np.ndarray, tip_t: np.ndarray, params: np.ndarray, posture: np.ndarray,
               lower: np.ndarray, upper: np.ndarray) -> tuple[bool, float]:
    """Iterate q (7,) in place towards ``target``; returns (converged, tip position error).
    params: tolerance, axis tolerance, lambda^2, max step, posture gain."""
    tol, axis_tol, lam2, max_step, gain = params[0], params[1], params[2], params[3], params[4]
    n = q.shape[0]
    Rs = np.empty((n, 3, 3))
    ps = np.empty((n, 3))
    J = np.empty((5, n))
    M = np.empty((5, 5))
    rhs = np.empty((5, 2))
    e = np.empty(5)
    bias = np.empty(n)
    tip = np.empty(3)
    axis = np.empty(3)
    for j in range(n):
        q[j] = min(max(q[j], lower[j]), upper[j])
    err = np.inf
    for it in range(iters + 1):
        frames_one(q, joint_R, joint_t, Rs, ps)
        R7, p7 = Rs[n - 1], ps[n - 1]
        for r in range(3):
            tip[r] = p7[r] + R7[r, 0] * tip_t[0] + R7[r, 1] * tip_t[1] + R7[r, 2] * tip_t[2]
            axis[r] = R7[r, 0] * tip_R[0, 2] + R7[r, 1] * tip_R[1, 2] + R7[r, 2] * tip_R[2, 2]
            e[r] = tip[r] - target[r]
        e[3], e[4] = axis[0], axis[1]
        err = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        tilt = np.arcsin(min(max(np.sqrt(axis[0] * axis[0] + axis[1] * axis[1]), 0.0), 1.0))
        if err <= tol and tilt <= axis_tol and axis[2] < 0:
            return True, err
        if it == iters:
            break
        for i in range(n):
            z0, z1, z2 = Rs[i, 0, 2], Rs[i, 1, 2], Rs[i, 2, 2]
            d0, d1, d2 = tip[0] - ps[i, 0], tip[1] - ps[i, 1], tip[2] - ps[i, 2]
            J[0, i] = z1 * d2 - z2 * d1  # linear: z_i x (tip - p_i)
            J[1, i] = z2 * d0 - z0 * d2
            J[2, i] = z0 * d1 - z1 * d0
            J[3, i] = z1 * axis[2] - z2 * axis[1]  # d(axis)/dq_i = z_i x axis, its x and y
            J[4, i] = z2 * axis[0] - z0 * axis[2]
            bias[i] = gain * (posture[i] - q[i])
        for r in range(5):  # M = J J^T + lambda^2 I; rhs = [e, J bias]
            for c in range(r + 1):
                s = 0.0
                for i in range(n):
                    s += J[r, i] * J[c, i]
                M[r, c] = s
            M[r, r] += lam2
            s = 0.0
            for i in range(n):
                s += J[r, i] * bias[i]
            rhs[r, 0], rhs[r, 1] = e[r], s
        for c in range(5):  # Cholesky, lower triangle of M in place
            s = M[c, c]
            for k in range(c):
                s -= M[c, k] * M[c, k]
            M[c, c] = np.sqrt(s)
            for r in range(c + 1, 5):
                s = M[r, c]
                for k in range(c):
                    s -= M[r, k] * M[c, k]
                M[r, c] = s / M[c, c]
        for m in range(2):  # forward then back substitution, both right-hand sides
            for r in range(5):
                s = rhs[r, m]
                for k in range(r):
                    s -= M[r, k] * rhs[k, m]
                rhs[r, m] = s / M[r, r]
            for r in range(4, -1, -1):
                s = rhs[r, m]
                for k in range(r + 1, 5):
                    s -= M[k, r] * rhs[k, m]
                rhs[r, m] = s / M[r, r]
        # dq = -J^T x_e + (bias - J^T x_b): the DLS step plus the null-space posture bias
        big = 0.0
        for i in range(n):
            s0, s1 = 0.0, 0.0
            for r in range(5):
                s0 += J[r, i] * rhs[r, 0]
                s1 += J[r, i] * rhs[r, 1]
            bias[i] = -s0 + (bias[i] - s1)
            big = max(big, abs(bias[i]))
        scale = max(1.0, big / max_step)
        for i in range(n):
            q[i] = min(max(q[i] + bias[i] / scale, lower[i]), upper[i])
    return False, err


@njit(cache=True)
def solve_batch(targets: np.ndarray, q0: np.ndarray, iters: int, joint_R: np.ndarray, joint_t: np.ndarray,
                tip_R: np.ndarray, tip_t: np.ndarray, params: np.ndarray, posture: np.ndarray,
                lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every target (B, 3) from its own start q0 (B, 7): (q (B, 7), converged (B,), error (B,))."""
    B = targets.shape[0]
    q = q0.copy()
    done = np.zeros(B, np.bool_)
    err = np.empty(B)
    for b in range(B):
        done[b], err[b] = _solve_one(q[b], targets[b], iters, joint_R, joint_t, tip_R, tip_t, params, posture,
                                     lower, upper)
    return q, done, err


@njit(cache=True)
def solve_chains(samples: np.ndarray, lengths: np.ndarray, q0: np.ndarray, iters: int, joint_R: np.ndarray,
                 joint_t: np.ndarray, tip_R: np.ndarray, tip_t: np.ndarray, params: np.ndarray, posture: np.ndarray,
                 lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warm-started chains along tip samples (C, L, 3), chain c using its first lengths[c]:
    sample 0 is q0[c]; each next one starts from the last solution extrapolated by the step
    before it (often converged at once). Returns joints (C, L, 7) (zero past a chain's end)
    and whether every sample of a chain converged (C,)."""
    C, L = samples.shape[0], samples.shape[1]
    n = q0.shape[1]
    Q = np.zeros((C, L, n))
    ok = np.ones(C, np.bool_)
    guess = np.empty(n)
    for c in range(C):
        Q[c, 0] = q0[c]
        for j in range(1, lengths[c]):
            for i in range(n):
                guess[i] = Q[c, j - 1, i] + (Q[c, j - 1, i] - Q[c, j - 2, i]) if j > 1 else Q[c, j - 1, i]
            conv, _ = _solve_one(guess, samples[c, j], iters, joint_R, joint_t, tip_R, tip_t, params, posture,
                                 lower, upper)
            ok[c] = ok[c] and conv
            Q[c, j] = guess
    return Q, ok
