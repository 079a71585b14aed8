"""Batched forward kinematics and pen-down IK of the Panda + pen model (numpy).

:class:`BatchKinematics` evaluates FK and the tip Jacobian for many configurations at once, from
the Pinocchio model's own joint placements (tests check it equals Pinocchio). It makes the
lock-step batched IK cheap: one numpy call serves a whole batch of drawings.

IK task (5-D): tip position (3) and the pen axis pointing straight down (its x, y components
zero; the rotation about the pen axis is free). Damped least squares
``dq = J^T (J J^T + lambda^2 I)^-1 (-e)`` with a null-space posture bias towards the ready pose,
steps clipped, joints projected into the feasibility limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, N_JOINTS, Q_READY, PandaModel


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (length 3), broadcasting; np.cross without its axis juggling."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


class BatchKinematics:
    """Vectorised FK / tip Jacobian over a batch of configurations (B, 7)."""

    def __init__(self, robot: PandaModel):
        self.joint_R, self.joint_t = robot.joint_R, robot.joint_t
        self.tip_R, self.tip_t = robot.tip_R, robot.tip_t

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rotations (B, 7, 3, 3) and origins (B, 7, 3) of joint frames 1..7 (after q)."""
        from trajectory_lib.robot import fk_kernel

        return fk_kernel.joint_frames(np.ascontiguousarray(q, float), self.joint_R, self.joint_t)

    def tip(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions (B, 3) and rotations (B, 3, 3)."""
        Rs, ps = self.joint_frames(q)
        R7, p7 = Rs[:, -1], ps[:, -1]
        return p7 + R7 @ self.tip_t, R7 @ self.tip_R

    def tip_and_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Tip position (B,3), pen axis (B,3) and the 6x7 world Jacobian [v; w] (B,6,7)."""
        Rs, ps = self.joint_frames(q)
        R7, p7 = Rs[:, -1], ps[:, -1]
        tip = p7 + R7 @ self.tip_t
        axis = (R7 @ self.tip_R)[:, :, 2]
        z = Rs[:, :, :, 2]  # joint axes in world (B, 7, 3)
        J = np.empty((q.shape[0], 6, N_JOINTS))
        J[:, :3] = _cross(z, tip[:, None, :] - ps).transpose(0, 2, 1)
        J[:, 3:] = z.transpose(0, 2, 1)
        return tip, axis, J


@dataclass(frozen=True)
class IKSettings:
    tolerance: float = 1e-4  # m, tip position (SPEC 3.2: 0.1 mm)
    axis_tolerance: float = 1e-3  # rad, pen tilt from vertical
    damping: float = 1e-3  # lambda of damped least squares
    max_step: float = 0.2  # rad, per joint per iteration
    posture_gain: float = 0.05  # null-space pull towards the posture per iteration
    max_iterations: int = 100


DOWN = np.array([0.0, 0.0, -1.0])


def _kernel_args(kin: BatchKinematics, settings: IKSettings, posture: np.ndarray, lower: np.ndarray,
                 upper: np.ndarray) -> tuple[np.ndarray, ...]:
    params = np.array([settings.tolerance, settings.axis_tolerance, settings.damping ** 2, settings.max_step,
                       settings.posture_gain])
    # C-ordered and writable, as compiled.py readies the kernels (pinocchio's rotations are
    # Fortran-ordered; another layout would compile another specialisation in every worker)
    c = np.ascontiguousarray
    return (c(kin.joint_R), c(kin.joint_t), c(kin.tip_R), c(kin.tip_t), params, c(posture, float), c(lower, float),
            c(upper, float))


def solve_ik(kin: BatchKinematics, targets: np.ndarray, q0: np.ndarray, settings: IKSettings,
             posture: np.ndarray = Q_READY, max_iterations: int | None = None,
             lower: np.ndarray = FEASIBLE_LOWER, upper: np.ndarray = FEASIBLE_UPPER
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched 5-D DLS IK, compiled (robot/ik_kernel.py). Returns (q (B,7), converged (B,), tip
    position error (B,))."""
    from trajectory_lib.robot import ik_kernel

    iters = settings.max_iterations if max_iterations is None else max_iterations
    targets = np.ascontiguousarray(targets, float).reshape(-1, 3)
    q0 = np.array(np.broadcast_to(q0, (len(targets), N_JOINTS)), float)
    return ik_kernel.solve_batch(targets, q0, iters, *_kernel_args(kin, settings, posture, lower, upper))


def solve_ik_chains(kin: BatchKinematics, samples: np.ndarray, lengths: np.ndarray, q0: np.ndarray,
                    settings: IKSettings, max_iterations: int, posture: np.ndarray = Q_READY,
                    lower: np.ndarray = FEASIBLE_LOWER, upper: np.ndarray = FEASIBLE_UPPER
                    ) -> tuple[np.ndarray, np.ndarray]:
    """IK along C chains of tip samples (C, L, 3), chain c over its first lengths[c], warm-started
    from q0 (C, 7) and then from the last two solutions (robot/ik_kernel.solve_chains).
    Returns joints (C, L, 7) and whether every sample of a chain converged (C,)."""
    from trajectory_lib.robot import ik_kernel

    samples, lengths = np.ascontiguousarray(samples, float), np.ascontiguousarray(lengths, np.int64)
    q0 = np.ascontiguousarray(q0, float).reshape(-1, N_JOINTS)
    # the kernel does not check bounds: a wrong length would read and write past the arrays
    if not (samples.ndim == 3 and samples.shape[2] == 3 and len(samples) == len(lengths) == len(q0)):
        raise ValueError(f"samples (C, L, 3), lengths (C,), q0 (C, 7): got {samples.shape}, {lengths.shape}, {q0.shape}")
    if len(lengths) and not (1 <= lengths.min() and lengths.max() <= samples.shape[1]):
        raise ValueError(f"chain lengths must lie in 1..{samples.shape[1]}")
    return ik_kernel.solve_chains(samples, lengths, q0, max_iterations, *_kernel_args(kin, settings, posture, lower, upper))


def solve_ik_numpy(kin: BatchKinematics, targets: np.ndarray, q0: np.ndarray, settings: IKSettings,
                   posture: np.ndarray = Q_READY, max_iterations: int | None = None,
                   lower: np.ndarray = FEASIBLE_LOWER, upper: np.ndarray = FEASIBLE_UPPER
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same IK vectorised in numpy over the batch: the compiled solver's reference in tests.
    Returns (q (B,7), converged (B,), tip position error (B,))."""
    q = np.clip(np.array(q0, float), lower, upper)
    B = len(q)
    done = np.zeros(B, bool)
    err = np.full(B, np.inf)
    iters = settings.max_iterations if max_iterations is None else max_iterations
    active = np.arange(B)
    lam2 = settings.damping ** 2
    eye5 = np.eye(5)
    for _ in range(iters + 1):
        qa = q[active]
        tip, axis, J6 = kin.tip_and_jacobian(qa)
        e = np.concatenate([tip - targets[active], axis[:, :2]], axis=1)  # (A, 5)
        pos_err = np.linalg.norm(e[:, :3], axis=1)
        tilt = np.arcsin(np.clip(np.linalg.norm(axis[:, :2], axis=1), 0, 1))
        ok = (pos_err <= settings.tolerance) & (tilt <= settings.axis_tolerance) & (axis[:, 2] < 0)
        err[active] = pos_err
        done[active[ok]] = True
        keep = ~ok
        if not keep.any() or _ == iters:
            break
        active, qa, e, J6, axis = active[keep], qa[keep], e[keep], J6[keep], axis[keep]
        # d(axis)/dq_i = w_i x axis; keep its x, y rows.
        Jw = J6[:, 3:]  # (A, 3, 7)
        Ja = _cross(Jw.transpose(0, 2, 1), axis[:, None, :]).transpose(0, 2, 1)[:, :2]
        J = np.concatenate([J6[:, :3], Ja], axis=1)  # (A, 5, 7)
        Jt = J.transpose(0, 2, 1)
        JJt = J @ Jt + lam2 * eye5
        # DLS step -J+ e plus the null-space posture bias (I - J+ J) k (posture - q): one solve
        bias = settings.posture_gain * (posture - qa)
        rhs = np.concatenate([e[:, :, None], J @ bias[:, :, None]], axis=2)  # (A, 5, 2)
        sol = Jt @ np.linalg.solve(JJt, rhs)  # (A, 7, 2)
        dq = -sol[:, :, 0] + (bias - sol[:, :, 1])
        scale = np.maximum(1.0, np.abs(dq).max(axis=1) / settings.max_step)
        q[active] = np.clip(qa + dq / scale[:, None], lower, upper)
    return q, done, err
