"""Repair of a decoded trajectory before the feasibility check (SPEC 8; issue: generated drawings
a robot can run).

A learned decoder is never exact: 0.1 % of a joint range moves the pen tip by ~0.5 cm, while the
check allows the tip 2 mm into the canvas. So even a good model's pen dips into the board or
floats above it at some steps. Learned planners close that gap after sampling (MPD guides its
samples with collision costs; MpiNets refine with a few optimisation steps); here a few
kinematic corrections, in this order:

1. **joint limits**: every joint clamped into the feasibility limits (less ``limit_margin``);
2. **joint steps**: a step larger than ``max_joint_step`` in some joint is spread linearly over
   the fewest neighbouring steps that keep every step within it;
3. **pen state** from the tip height over the canvas, with hysteresis: a pen-up tip goes down
   below ``pen_down_below``, a pen-down tip goes up above ``pen_up_above`` (between the two the
   state holds), or the state a model's pen head gives (``pen_down``; off the canvas the pen
   stays up); then runs shorter than ``min_run`` steps between two runs of the other state
   (a one-step flicker) take their neighbours' state, so a flicker does not split a stroke.
   The defaults sit between the surface and the dataset's 30 mm pen lift;
4. **projection**: every pen-down tip farther than ``surface_tolerance`` from the drawing
   surface is put on it, x and y unchanged, the pen's orientation (its tilt) kept: damped
   least squares on the 6-D tip pose, warm-started from the decoded joints;
5. **lift**: every pen-up tip lower than ``clearance`` above what lies under it (the canvas or
   the table) is lifted to that height, the same way.

Everything changed is counted (:class:`RepairReport`). Repair does not judge: the feasibility
check (simulation/feasibility.py) runs after it, and an unchecked trajectory is never exported.
A trajectory the check accepts stays accepted (tested on dataset trajectories: their pen-down
tips lie within 0.1 mm of the surface and their pen-up tips 30 mm above it, so nothing moves).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER
from trajectory_lib.simulation.checks import over_canvas


@dataclass(frozen=True)
class RepairConfig:
    enabled: bool = True  # generate.repair: off reports the raw decoder's rate only
    pen_down_below: float = 0.012  # m above the surface: a pen-up tip lower than this puts the pen down
    pen_up_above: float = 0.018  # m: a pen-down tip higher than this lifts the pen
    min_run: int = 2  # steps: a shorter pen run between two of the other state is a flicker
    surface_tolerance: float = 0.0002  # m: pen-down tips this close to the surface stay as they are
    clearance: float = 0.010  # m: pen-up tips lower than this above the canvas or table are lifted to it
    max_joint_step: float = 0.24  # rad: steps are spread to at most this (the check allows 0.25)
    limit_margin: float = 1e-4  # rad inside the feasibility limits
    ik_iterations: int = 20
    ik_tolerance: float = 1e-5  # m: a projected tip this close to its target is done
    ik_damping: float = 1e-3

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class RepairReport:
    steps_clamped: int  # states with a joint clamped into the limits
    steps_respread: int  # states moved to spread an over-large joint step
    flickers: int  # pen runs shorter than min_run that took their neighbours' state
    pen_down_steps: int
    steps_projected: int  # pen-down tips put on the surface
    steps_lifted: int  # pen-up tips lifted to the clearance
    max_tip_correction_mm: float  # largest tip move of projection and lift
    median_tip_correction_mm: float  # median tip move over the steps projected or lifted (0 if none)
    max_joint_correction_rad: float  # largest joint change of the whole repair
    ik_unconverged: int  # corrected tips left farther than ik_tolerance from their target

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Repaired:
    joints: np.ndarray  # (n, 7) rad
    pen_down: np.ndarray  # (n,) bool, the pen state repair chose
    report: RepairReport


def repair(joints: np.ndarray, kin: BatchKinematics, canvas: CanvasConfig, cfg: RepairConfig = RepairConfig(),
           pen_down: np.ndarray | None = None) -> Repaired:
    """The corrections of the module docstring on one trajectory (n, 7) rad (finite). ``pen_down``
    (n,) bool, when given, is the pen state to draw with instead of step 3's reading of the
    heights (a decoder that outputs its pen state); off the canvas the pen stays up."""
    q0 = np.asarray(joints, float)
    if not np.isfinite(q0).all():
        raise ValueError("repair needs finite joints (the check rejects non-finite ones as they are)")
    lower, upper = FEASIBLE_LOWER + cfg.limit_margin, FEASIBLE_UPPER - cfg.limit_margin
    q = np.clip(q0, lower, upper)
    clamped = int((q != q0).any(axis=1).sum())
    q, respread = spread_joint_steps(q, cfg.max_joint_step)
    tips, rot = kin.tip(q)
    over = over_canvas(tips, canvas)
    surface_z = canvas.center_xyz[2]
    height = np.where(over, tips[:, 2] - surface_z, np.inf)  # over the drawing surface
    if pen_down is None:
        down, flickers = pen_state_with_hysteresis(height, cfg.pen_down_below, cfg.pen_up_above, cfg.min_run)
    else:
        down, flickers = merge_flickers(np.asarray(pen_down, bool) & over, cfg.min_run)
    under_z = np.where(over, surface_z, 0.0)  # what a pen-up tip must clear: the canvas or the table
    project = down & (np.abs(tips[:, 2] - surface_z) > cfg.surface_tolerance)
    lift = ~down & (tips[:, 2] - under_z < cfg.clearance)
    target_z = np.where(down, surface_z, under_z + cfg.clearance)
    fix = np.flatnonzero(project | lift)
    unconverged, tip_move, tip_median = 0, 0.0, 0.0
    if len(fix):
        targets = tips[fix].copy()
        targets[:, 2] = target_z[fix]
        q[fix], err = solve_pose(kin, q[fix], targets, rot[fix], cfg, lower, upper)
        unconverged = int((err > cfg.ik_tolerance).sum())
        moves = np.linalg.norm(kin.tip(q[fix])[0] - tips[fix], axis=1)
        tip_move, tip_median = float(moves.max()), float(np.median(moves))
    report = RepairReport(clamped, respread, flickers, int(down.sum()), int(project.sum()), int(lift.sum()),
                          1e3 * tip_move, 1e3 * tip_median, float(np.abs(q - q0).max(initial=0.0)), unconverged)
    return Repaired(q, down, report)


def pen_state_with_hysteresis(height: np.ndarray, down_below: float, up_above: float, min_run: int
                              ) -> tuple[np.ndarray, int]:
    """(pen down (n,), flickers merged) from tip heights (+inf off the canvas): module step 3."""
    if not down_below <= up_above:
        raise ValueError(f"pen_down_below {down_below} must not exceed pen_up_above {up_above}")
    down = np.empty(len(height), bool)
    state = bool(len(height)) and bool(height[0] <= (down_below + up_above) / 2)  # the first step: the midpoint
    for i, h in enumerate(height.tolist()):
        state = h <= up_above if state else h < down_below
        down[i] = state
    return merge_flickers(down, min_run)


def merge_flickers(down: np.ndarray, min_run: int) -> tuple[np.ndarray, int]:
    """(pen down (n,), flickers merged): a run shorter than ``min_run`` between two runs of the
    other state takes their state (module step 3)."""
    down = down.copy()
    flickers = 0
    if min_run > 1 and len(down):
        edges = np.flatnonzero(np.diff(down.astype(np.int8))) + 1
        starts, ends = np.concatenate([[0], edges]), np.concatenate([edges, [len(down)]])
        for k in range(1, len(starts) - 1):  # inner runs only: both neighbours are the other state
            a, b = starts[k], ends[k]
            if b - a < min_run and down[a - 1] == down[b] != down[a]:
                down[a:b] = down[a - 1]
                flickers += 1
    return down, flickers


def spread_joint_steps(q: np.ndarray, max_step: float) -> tuple[np.ndarray, int]:
    """Every joint step within ``max_step``: an over-large step is replaced by a straight line in
    joint space over the narrowest window around it that keeps each step within the bound.
    Returns (joints, states moved)."""
    q = q.copy()
    n, moved = len(q), np.zeros(len(q), bool)
    for _ in range(n):
        steps = np.abs(np.diff(q, axis=0)).max(axis=1, initial=0.0)
        bad = np.flatnonzero(steps > max_step)
        if not len(bad):
            break
        a, b = int(bad[0]), int(bad[0]) + 1
        while np.abs(q[b] - q[a]).max() / (b - a) > max_step and (a > 0 or b < n - 1):
            a, b = max(a - 1, 0), min(b + 1, n - 1)
        t = (np.arange(a, b + 1) - a) / (b - a)
        q[a:b + 1] = q[a] + t[:, None] * (q[b] - q[a])
        moved[a + 1:b] = True
    return q, int(moved.sum())


def solve_pose(kin: BatchKinematics, q0: np.ndarray, targets: np.ndarray, rotations: np.ndarray, cfg: RepairConfig,
               lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Damped least squares on the 6-D tip pose (target positions (B, 3), rotations (B, 3, 3)
    kept), batched: ``dq = J^T (J J^T + lambda^2 I)^-1 e``. Returns (q (B, 7), tip error (B,))."""
    q = np.array(q0, float)
    lam2 = cfg.ik_damping ** 2
    err = np.full(len(q), np.inf)
    for it in range(cfg.ik_iterations + 1):
        Rs, ps = kin.joint_frames(q)
        R7 = Rs[:, -1]
        tip = ps[:, -1] + R7 @ kin.tip_t
        R = R7 @ kin.tip_R
        e_p = targets - tip
        err = np.linalg.norm(e_p, axis=1)
        if it == cfg.ik_iterations or err.max() <= cfg.ik_tolerance:
            break
        # rotation error: R_target R^T = exp([w]) ~ I + [w] for the small angles here
        E = rotations @ R.transpose(0, 2, 1)
        w = 0.5 * np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)
        z = Rs[:, :, :, 2]  # joint axes (B, 7, 3)
        J = np.concatenate([np.cross(z, tip[:, None, :] - ps).transpose(0, 2, 1), z.transpose(0, 2, 1)], axis=1)
        e = np.concatenate([e_p, w], axis=1)[:, :, None]
        dq = (J.transpose(0, 2, 1) @ np.linalg.solve(J @ J.transpose(0, 2, 1) + lam2 * np.eye(6), e))[:, :, 0]
        q = np.clip(q + dq, lower, upper)
    return q, err

