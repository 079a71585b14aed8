"""Validation of a planned trajectory in pybullet: every one of the 512 states (SPEC 4).

Rejection reasons, checked in this order (the first one found is reported):

* ``non_finite``: a NaN or infinite joint value (checked first: every later check is a
  comparison, and comparisons are false for NaN);
* ``joint_limits``: a joint outside the feasibility limits;
* ``joint_step``: consecutive states differ by more than ``max_joint_step`` in a joint;
* ``self_collision`` / ``collision``: robot-robot or robot-scene contact (penetration);
  the pen may touch the canvas only on pen-down steps (and, with the certified check, on the
  motion next to them);
* ``uncertified`` (certified check only): the motion between two steps could not be certified
  collision-free (a contact within micrometres of the tolerance);
* ``tip_error``: pen-down tip farther than ``max_tip_error`` (1 mm) from the commanded stroke;
* ``pen_up_clearance``: pen-up tip below ``pen_up_clearance`` over the canvas (or the table).

Collision checking, ``collision_check``:

* ``certified`` (default, ``certified.py``): every state *and the straight motion between
  states* certified collision-free in pybullet's mesh geometry, pair by pair, from sphere-cover
  bounds and, where those cannot decide, pybullet's exact distances: ~12 pybullet
  configurations per drawing. The fastest check as well (benchmarks/validator_benchmark.py:
  ~0.25x the exhaustive time per drawing; its inner loops are compiled, ``kernels.py``). Tests:
  the same verdicts as the exhaustive check on 2,048 real trajectories; every state it rejects
  is rejected; a block passed through between two states is found. Tip positions from the
  numpy kinematics, checked against pybullet's wherever pybullet is set.
* ``exhaustive``: pybullet queried at each of the 512 states, nothing in between (the
  reference in tests); tip positions from pybullet at every state.

:class:`Validator` composes the pure checks (``checks.py``) with the world's queries
(``world.py``, ``certified.py``); :func:`validation_session` opens both.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PandaModel
from trajectory_lib.simulation import checks
from trajectory_lib.simulation.certified import CertifiedChecker, CertifiedConfig
from trajectory_lib.simulation.world import PybulletWorld


@dataclass(frozen=True)
class ValidationConfig:
    max_tip_error: float = 0.001  # m, pen-down tip to the commanded polyline (SPEC 4)
    max_joint_step: float = 0.25  # rad, between consecutive steps
    pen_up_clearance: float = 0.005  # m
    penetration_tolerance: float = 1e-4  # m, contact distances above -tol are touching, not colliding
    collision_check: Literal["certified", "exhaustive"] = "certified"
    certified: CertifiedConfig = field(default_factory=CertifiedConfig)


@dataclass(frozen=True)
class ValidationResult:
    valid: bool
    reason: str  # "" when valid
    detail: str
    max_tip_error: float  # m over pen-down steps (NaN for non-finite joints)
    min_pen_up_clearance: float  # m
    tip_xyz: np.ndarray  # (n, 3) tip positions, world frame (NaN for non-finite joints)
    queries: int = 0  # pybullet collision queries made
    step: int = -1  # first failing step (-1 when valid)


class Validator:
    """The build's validator over one pybullet world."""

    def __init__(self, world: PybulletWorld, config: ValidationConfig):
        if config.collision_check not in ("certified", "exhaustive"):
            raise ValueError(f"collision_check {config.collision_check!r}: must be certified or exhaustive")
        self.world, self.config = world, config
        self.certifier = CertifiedChecker(world, config.certified) if config.collision_check == "certified" else None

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
        if self.certifier is None:
            replay = self.world.replay(joints, pen_down, check_collisions=first is None)
            queries = len(joints) if first is None else 0
        elif first is None:
            replay = self.certifier.check(joints, pen_down)
            queries = replay.queries
        else:  # a joint violation: tips only, for the report
            replay, queries = self.certifier.tips_only(joints), 0
        tips = replay.tips
        errors = checks.tip_errors(tips, pen_down, stroke, polylines)
        _, heights = checks.pen_up_heights(tips, pen_down, self.world.scene.canvas)
        first = (first or replay.collision or checks.tip_error(errors, stroke, cfg.max_tip_error)
                 or checks.pen_up_clearance(tips, pen_down, self.world.scene.canvas, cfg.pen_up_clearance))
        return ValidationResult(first is None, first.reason if first else "", first.detail if first else "",
                                float(errors.max(initial=0.0)), float(heights.min(initial=np.inf)), tips, queries,
                                first.step if first else -1)


@contextmanager
def validation_session(robot: PandaModel, scene: SceneConfig, config: ValidationConfig) -> Iterator[Validator]:
    """A validator over a fresh pybullet world, closed on exit."""
    with PybulletWorld(robot, scene, config.penetration_tolerance) as world:
        yield Validator(world, config)
