"""Feasibility of trajectories nobody planned (a model's output) in the build's pybullet scene.

A generated trajectory has no strokes and no pen flags: the pen is *down* where its tip is over
the canvas and at most ``pen_down_height`` above the drawing surface (below it counts as down
too). Rules, checked in this order (the first one found is reported with its step):

* ``non_finite``: a NaN or infinite joint value (before anything reaches pybullet);
* ``joint_limits``: a joint outside the feasibility limits (robot/panda.py);
* ``joint_step``: consecutive states differ by more than ``max_joint_step`` in a joint;
* ``self_collision`` / ``collision``: robot-robot contact, or any link with the table, the canvas
  board or an obstacle; the only contact allowed is the pen with the canvas on pen-down steps
  (the same replay as the build's validator, simulation/world.py). The motion *between* two
  states is checked too, at interpolated sub-states no more than ``max_substep`` apart in any
  joint (a model may jump 0.25 rad, ~20 cm at the tip, between states); a sub-state is pen-down
  only when both its states are. This is a denser sampling, not a certificate;
* ``pen_penetration``: the tip deeper than ``max_penetration`` below the drawing surface.

Unlike the build's validator there is no tip-error or pen-up-clearance rule: there is no
commanded stroke to compare with, and the pen state is read from the height itself.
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

REASONS = ("non_finite", "joint_limits", "joint_step", "self_collision", "collision", "pen_penetration")


@dataclass(frozen=True)
class FeasibilityConfig:
    max_joint_step: float = 0.25  # rad between consecutive steps (the build's bound)
    pen_down_height: float = 0.002  # m: tip at most this above the surface (over the canvas) = pen down
    max_penetration: float = 0.002  # m: deepest allowed tip below the drawing surface
    penetration_tolerance: float = 1e-4  # m: contact distances above -tol are touching, not colliding
    max_substep: float = 0.05  # rad: the motion between states is checked at sub-states this close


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
        tips = self.world.replay(q, np.zeros(len(q), bool), check_collisions=False).tips
        down, height = pen_state(tips, self.world.scene, cfg.pen_down_height)
        if first is None:
            dense, dense_down, origin = _densify(q, down, cfg.max_substep)
            hit = self.world.replay(dense, dense_down).collision
            if hit is not None:
                s = int(origin[hit.step])
                exact = np.array_equal(dense[hit.step], q[s])
                where = f"step {s}" if exact else f"between steps {s - 1} and {s}"
                first = Violation(hit.reason, s, where + hit.detail[hit.detail.index(":"):])
        depth = np.where(np.isfinite(height), -height, 0.0)
        if first is None and depth.max(initial=0.0) > cfg.max_penetration:
            s = int(np.argmax(depth))
            first = Violation("pen_penetration", s, f"step {s}: tip {depth[s] * 1e3:.2f} mm below the surface "
                                                    f"(at most {cfg.max_penetration * 1e3:.1f})")
        return Feasibility(first is None, first.reason if first else "", first.step if first else -1,
                           first.detail if first else "", down, tips, float(max(depth.max(initial=0.0), 0.0)))


def _densify(q: np.ndarray, down: np.ndarray, max_substep: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States with interpolated sub-states between any two more than ``max_substep`` apart:
    (states, pen down, the original step each belongs to: the state it moves towards)."""
    k = np.maximum(1, np.ceil(np.abs(np.diff(q, axis=0)).max(axis=1, initial=0.0) / max_substep)).astype(int)
    if (k == 1).all():
        return q, down, np.arange(len(q))
    states, pens, origin = [q[:1]], [down[:1]], [np.zeros(1, int)]
    for i, n in enumerate(k.tolist()):
        f = np.arange(1, n + 1) / n
        sub = q[i] + f[:, None] * (q[i + 1] - q[i])
        sub[-1] = q[i + 1]  # exactly the state, not its rounding
        states.append(sub)
        pen = np.full(n, bool(down[i] and down[i + 1]))
        pen[-1] = down[i + 1]  # the last one is state i + 1 itself
        pens.append(pen)
        origin.append(np.full(n, i + 1))
    return np.concatenate(states), np.concatenate(pens), np.concatenate(origin)


@contextmanager
def feasibility_session(robot: PandaModel, scene: SceneConfig, config: FeasibilityConfig) -> Iterator[FeasibilityChecker]:
    """A checker over a fresh pybullet world, closed on exit."""
    with PybulletWorld(robot, scene, config.penetration_tolerance) as world:
        yield FeasibilityChecker(world, config)
