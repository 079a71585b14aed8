"""Validation of a planned trajectory in pybullet: every one of the 512 states (SPEC 4).

Rejection reasons, checked in this order (the first one found is reported):

* ``non_finite``: a NaN or infinite joint value (checked first: every later check is a
  comparison, and comparisons are false for NaN);
* ``joint_limits``: a joint outside the feasibility limits;
* ``joint_step``: consecutive states differ by more than ``max_joint_step`` in a joint;
* ``self_collision`` / ``collision``: robot-robot or robot-scene contact (penetration);
  the pen may touch the canvas only on pen-down steps;
* ``tip_error``: pen-down tip farther than ``max_tip_error`` (1 mm) from the commanded stroke;
* ``pen_up_clearance``: pen-up tip below ``pen_up_clearance`` over the canvas (or the table).

:class:`Validator` composes the pure checks (``checks.py``) with the world's replay
(``world.py``); :func:`validation_session` opens both.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PandaModel
from trajectory_lib.simulation import checks
from trajectory_lib.simulation.world import PybulletWorld


@dataclass(frozen=True)
class ValidationConfig:
    max_tip_error: float = 0.001  # m, pen-down tip to the commanded polyline (SPEC 4)
    max_joint_step: float = 0.25  # rad, between consecutive steps
    pen_up_clearance: float = 0.005  # m
    penetration_tolerance: float = 1e-4  # m, contact distances above -tol are touching, not colliding


@dataclass(frozen=True)
class ValidationResult:
    valid: bool
    reason: str  # "" when valid
    detail: str
    max_tip_error: float  # m over pen-down steps (NaN for non-finite joints)
    min_pen_up_clearance: float  # m
    tip_xyz: np.ndarray  # (n, 3) pybullet's tip positions (NaN for non-finite joints)


class Validator:
    """The build's validator over one pybullet world."""

    def __init__(self, world: PybulletWorld, config: ValidationConfig):
        self.world, self.config = world, config

    def validate(self, joints: np.ndarray, pen_down: np.ndarray, stroke: np.ndarray,
                 polylines: list[np.ndarray]) -> ValidationResult:
        cfg = self.config
        joints = np.asarray(joints, float)
        pen_down = np.asarray(pen_down, bool)
        bad = checks.non_finite(joints)
        if bad:  # never hand NaN to pybullet
            return ValidationResult(False, bad.reason, bad.detail, float("nan"), float("nan"),
                                    np.full((len(joints), 3), np.nan))
        first = checks.joint_limits(joints, FEASIBLE_LOWER, FEASIBLE_UPPER) or checks.joint_steps(
            joints, cfg.max_joint_step)
        replay = self.world.replay(joints, pen_down, check_collisions=first is None)
        tips = replay.tips
        errors = checks.tip_errors(tips, pen_down, stroke, polylines)
        _, heights = checks.pen_up_heights(tips, pen_down, self.world.scene.canvas)
        first = (first or replay.collision or checks.tip_error(errors, stroke, cfg.max_tip_error)
                 or checks.pen_up_clearance(tips, pen_down, self.world.scene.canvas, cfg.pen_up_clearance))
        return ValidationResult(first is None, first.reason if first else "", first.detail if first else "",
                                float(errors.max(initial=0.0)), float(heights.min(initial=np.inf)), tips)


@contextmanager
def validation_session(robot: PandaModel, scene: SceneConfig, config: ValidationConfig) -> Iterator[Validator]:
    """A validator over a fresh pybullet world, closed on exit."""
    with PybulletWorld(robot, scene, config.penetration_tolerance) as world:
        yield Validator(world, config)
