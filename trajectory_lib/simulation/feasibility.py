"""Feasibility of trajectories nobody planned (a model's output) in the build's pybullet scene.

A generated trajectory has no strokes and no pen flags: the pen is *down* where its tip is over
the canvas and at most ``pen_down_height`` above the drawing surface (below it counts as down
too). The motion *between* two states is checked as well, at interpolated sub-states no more
than ``max_substep`` apart in any joint (a model may jump 0.25 rad, ~20 cm at the tip, between
states); every sub-state takes its pen state from its own tip height, like a state. This is a
denser sampling, not a certificate. Rules, checked in this order (the first one found is
reported with its step):

* ``non_finite``: a NaN or infinite joint value (before anything reaches pybullet);
* ``joint_limits``: a joint outside the feasibility limits (robot/panda.py);
* ``joint_step``: consecutive states differ by more than ``max_joint_step`` in a joint;
* ``pen_penetration``: a state or sub-state over the canvas with its tip deeper than
  ``pen_compliance_mm`` below the drawing surface, reported with its depth. It runs before the
  collision rule: a pen pushed through the 5 mm board would otherwise be reported as a
  collision of the pen with the table;
* ``self_collision`` / ``collision``: robot-robot contact, or any link with the table, the canvas
  board or an obstacle (the same replay as the build's validator, simulation/world.py). The only
  contacts allowed are the pen's with the board and the table on pen-down states: a pen at most
  ``pen_compliance_mm`` deep is held by a compliant holder that retracts it;
* ``empty_drawing``: fewer than ``min_pen_down_fraction`` of the states are pen-down, so the
  trajectory draws (almost) nothing: a pen hovering over the canvas collides with nothing, but it
  is no drawing (the dataset's drawings are 20-60 % pen-down).

``pen_compliance_mm``: how far below the surface the commanded tip may go. 2 mm (the default)
suits a rigid pen in a stiff holder, the build's own assumption; drawing robots and plotters
mostly hold the pen in a spring-loaded holder with 5-10 mm of travel (8 mm is the study's
compliant setting). Unlike the build's validator there is no tip-error or pen-up-clearance
rule: there is no commanded stroke to compare with, and the pen state is read from the height.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PandaModel
from trajectory_lib.simulation import checks
from trajectory_lib.simulation.checks import Violation
from trajectory_lib.simulation.world import PybulletWorld

REASONS = ("non_finite", "joint_limits", "joint_step", "pen_penetration", "self_collision", "collision",
           "empty_drawing")


@dataclass(frozen=True)
class FeasibilityConfig:
    max_joint_step: float = 0.25  # rad between consecutive steps (the build's bound)
    pen_down_height: float = 0.002  # m: tip at most this above the surface (over the canvas) = pen down
    pen_compliance_mm: float = 2.0  # deepest allowed tip below the drawing surface (rigid pen: 2; compliant: 8)
    penetration_tolerance: float = 1e-4  # m: contact distances above -tol are touching, not colliding
    max_substep: float = 0.05  # rad: the motion between states is checked at sub-states this close
    min_pen_down_fraction: float = 0.05  # of the states: fewer pen-down ones draw nothing (empty_drawing)


@dataclass(frozen=True)
class Feasibility:
    valid: bool
    reason: str  # "" when valid, else one of REASONS
    step: int  # first failing step, -1 when valid
    detail: str
    pen_down: np.ndarray  # (n,) bool, read from the tip height
    tips: np.ndarray  # (n, 3) pybullet's tip positions, world frame (NaN for non-finite joints)
    max_depth: float  # m, deepest tip below the surface (0 if never below)


def pen_state(tips: np.ndarray, scene: SceneConfig, pen_down_height: float) -> tuple[np.ndarray, np.ndarray]:
    """(pen down (n,), tip height above the drawing surface (n,); +inf off the canvas)."""
    over = checks.over_canvas(tips, scene.canvas)
    height = np.where(over, tips[:, 2] - scene.canvas.center_xyz[2], np.inf)
    return height <= pen_down_height, height


class FeasibilityChecker:
    """The rules above over one pybullet world."""

    def __init__(self, world: PybulletWorld, config: FeasibilityConfig):
        self.world, self.config = world, config

    def check(self, joints: np.ndarray) -> Feasibility:
        cfg = self.config
        q = np.asarray(joints, float)
        bad = checks.non_finite(q)
        if bad:
            return Feasibility(False, bad.reason, bad.step, bad.detail, np.zeros(len(q), bool),
                               np.full((len(q), 3), np.nan), float("nan"))
        first = checks.joint_limits(q, FEASIBLE_LOWER, FEASIBLE_UPPER) or checks.joint_steps(q, cfg.max_joint_step)
        # a joint violation is reported as it is: no sub-states, tips of the states for the report
        dense, origin = (q, np.arange(len(q))) if first else _densify(q, cfg.max_substep)
        dense_tips = self.world.replay(dense, np.zeros(len(dense), bool), check_collisions=False).tips
        dense_down, height = pen_state(dense_tips, self.world.scene, cfg.pen_down_height)
        states = np.searchsorted(origin, np.arange(len(q)), side="right") - 1  # last of each origin: the state
        depth = np.where(np.isfinite(height), -height, 0.0)
        deepest = float(max(depth.max(initial=0.0), 0.0))
        if first is None and deepest > cfg.pen_compliance_mm * 1e-3:
            d = int(np.argmax(depth > cfg.pen_compliance_mm * 1e-3))
            first = Violation("pen_penetration", int(origin[d]),
                              f"{_where(dense, q, origin, d)}: tip {depth[d] * 1e3:.2f} mm below the surface "
                              f"(deepest {deepest * 1e3:.2f} mm; the pen's compliance is {cfg.pen_compliance_mm:g} mm)")
        if first is None:
            hit = self.world.replay(dense, dense_down, compliant_pen=True).collision
            if hit is not None:
                first = Violation(hit.reason, int(origin[hit.step]),
                                  _where(dense, q, origin, hit.step) + hit.detail[hit.detail.index(":"):])
        down = dense_down[states]
        if first is None and down.mean() < cfg.min_pen_down_fraction:
            first = Violation("empty_drawing", -1, f"{int(down.sum())} of {len(q)} states pen-down "
                                                   f"(at least {cfg.min_pen_down_fraction:.0%})")
        return Feasibility(first is None, first.reason if first else "", first.step if first else -1,
                           first.detail if first else "", down, dense_tips[states], deepest)


def _where(dense: np.ndarray, q: np.ndarray, origin: np.ndarray, d: int) -> str:
    """'step s' for a state, 'between steps s - 1 and s' for a sub-state before state s."""
    s = int(origin[d])
    return f"step {s}" if np.array_equal(dense[d], q[s]) else f"between steps {s - 1} and {s}"


def _densify(q: np.ndarray, max_substep: float) -> tuple[np.ndarray, np.ndarray]:
    """States with interpolated sub-states between any two more than ``max_substep`` apart:
    (states, the original step each belongs to: the state it moves towards, last of its group)."""
    k = np.maximum(1, np.ceil(np.abs(np.diff(q, axis=0)).max(axis=1, initial=0.0) / max_substep)).astype(int)
    if (k == 1).all():
        return q, np.arange(len(q))
    states, origin = [q[:1]], [np.zeros(1, int)]
    for i, n in enumerate(k.tolist()):
        f = np.arange(1, n + 1) / n
        sub = q[i] + f[:, None] * (q[i + 1] - q[i])
        sub[-1] = q[i + 1]  # exactly the state, not its rounding
        states.append(sub)
        origin.append(np.full(n, i + 1))
    return np.concatenate(states), np.concatenate(origin)


@contextmanager
def feasibility_session(robot: PandaModel, scene: SceneConfig, config: FeasibilityConfig) -> Iterator[FeasibilityChecker]:
    """A checker over a fresh pybullet world, closed on exit."""
    with PybulletWorld(robot, scene, config.penetration_tolerance) as world:
        yield FeasibilityChecker(world, config)
