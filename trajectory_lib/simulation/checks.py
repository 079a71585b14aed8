"""Pure checks of a joint trajectory and its pen-tip positions (SPEC 4, SPEC 8).

No simulator here: each check takes arrays and returns the first :class:`Violation` or None.
The build's validator and the feasibility check of generated trajectories compose them with the
pybullet world's queries. Comparisons are false for NaN, so ``non_finite`` must run first:
every other check assumes finite input.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.core.config import CanvasConfig


@dataclass(frozen=True)
class Violation:
    reason: str  # a rejection reason, e.g. "joint_limits"
    step: int  # first failing step
    detail: str  # one line for people


def non_finite(joints: np.ndarray) -> Violation | None:
    """Any NaN or infinite joint value (the other checks would pass NaN silently)."""
    bad = ~np.isfinite(joints)
    if not bad.any():
        return None
    s, j = np.argwhere(bad)[0]
    return Violation("non_finite", int(s), f"step {s}: joint {j + 1} = {joints[s, j]}")


def joint_limits(joints: np.ndarray, lower: np.ndarray, upper: np.ndarray, eps: float = 1e-9) -> Violation | None:
    out = (joints < lower - eps) | (joints > upper + eps)
    if not out.any():
        return None
    s, j = np.argwhere(out)[0]
    return Violation("joint_limits", int(s), f"step {s}: joint {j + 1} = {joints[s, j]:.4f} rad")


def joint_steps(joints: np.ndarray, max_step: float) -> Violation | None:
    """No joint moves more than ``max_step`` rad between consecutive states. Reports the largest."""
    steps = np.abs(np.diff(joints, axis=0))
    if steps.max(initial=0) <= max_step:
        return None
    s, j = np.unravel_index(np.argmax(steps), steps.shape)
    return Violation("joint_step", int(s), f"step {s}->{s + 1}: joint {j + 1} moves {steps[s, j]:.3f} rad")


def tip_errors(tips: np.ndarray, pen_down: np.ndarray, stroke: np.ndarray, polylines: list[np.ndarray]) -> np.ndarray:
    """Per step, the pen-down tip's distance to its commanded stroke polyline (0 on pen-up)."""
    err = np.zeros(len(tips))
    for k, poly in enumerate(polylines):
        on_k = np.nonzero(pen_down & (stroke == k))[0]
        if len(on_k):
            err[on_k] = points_polyline_distance(tips[on_k], poly)
    return err


def tip_error(errors: np.ndarray, stroke: np.ndarray, max_error: float) -> Violation | None:
    if errors.max(initial=0.0) <= max_error:
        return None
    s = int(np.argmax(errors))
    return Violation("tip_error", s, f"step {s}: {errors[s] * 1e3:.3f} mm from stroke {stroke[s]}")


def pen_up_heights(tips: np.ndarray, pen_down: np.ndarray, canvas: CanvasConfig) -> tuple[np.ndarray, np.ndarray]:
    """(pen-up step indices, tip height above what lies under it: the canvas or the table)."""
    up = np.nonzero(~pen_down)[0]
    surface = np.where(over_canvas(tips[up], canvas), canvas.center_xyz[2], 0.0)
    return up, tips[up, 2] - surface


def pen_up_clearance(tips: np.ndarray, pen_down: np.ndarray, canvas: CanvasConfig,
                     min_clearance: float) -> Violation | None:
    up, height = pen_up_heights(tips, pen_down, canvas)
    if height.min(initial=np.inf) >= min_clearance:
        return None
    k = int(np.argmin(height))
    s = int(up[k])
    return Violation("pen_up_clearance", s, f"step {s}: tip {height[k] * 1e3:.2f} mm above the surface")


def over_canvas(p: np.ndarray, canvas: CanvasConfig) -> np.ndarray:
    """Which points (n, 3) lie over the canvas square (in its own yawed frame)."""
    cs, sn = np.cos(canvas.yaw), np.sin(canvas.yaw)
    d = p[:, :2] - np.array(canvas.center_xyz[:2])
    local = np.column_stack([cs * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + cs * d[:, 1]])
    return (np.abs(local) <= canvas.size / 2).all(axis=1)


def points_polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) to the polyline (m, 3) (compiled: ``kernels.py``)."""
    from trajectory_lib.simulation import kernels

    return kernels.points_polyline_distance(np.ascontiguousarray(p, float), np.ascontiguousarray(poly, float))
