"""Repair before the feasibility check (generation/repair.py) on real planned trajectories, judged
by the real pybullet check (simulation/feasibility.py)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.planned import planned_batches
from trajectory_lib.core.config import RunConfig
from trajectory_lib.generation.repair import (RepairConfig, pen_state_with_hysteresis, repair, solve_pose,
                                              spread_joint_steps)
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER, PandaModel
from trajectory_lib.simulation.feasibility import FeasibilityConfig, feasibility_session

pytestmark = pytest.mark.slow  # plans real drawings and checks every repair in pybullet: not in the quick tier

TASKS = ["ant", "apple", "cactus", "face"]
PER_TASK = 52  # 208 trajectories


@pytest.fixture(scope="module")
def planned(sample_dir, tmp_path_factory):
    """208 real trajectories (rad) with their planned pen state, and the scene they were planned in."""
    cfg = RunConfig()
    batches = planned_batches(sample_dir, tmp_path_factory.mktemp("repair"), TASKS, PER_TASK, cfg)
    joints, pen = [], []
    for b in batches:
        with np.load(b) as d:
            joints.append(d["joints"].astype(np.float64))
            pen.append(d["pen"].astype(bool))
    robot = PandaModel(tip_offset=cfg.pen.tip_offset)
    from dataclasses import asdict

    scene = SceneConfig.from_dict(cfg.canvas, asdict(cfg.scene))
    return np.concatenate(joints), np.concatenate(pen), scene, robot


@pytest.fixture(scope="module")
def checker(planned):
    _, _, scene, robot = planned
    with feasibility_session(robot, scene, FeasibilityConfig()) as c:
        yield c


def test_repair_never_turns_an_accepted_dataset_trajectory_into_a_rejected_one(planned, checker):
    joints, pen, scene, robot = planned
    assert len(joints) >= 200
    kin = BatchKinematics(robot)
    for q, planned_pen in zip(joints, pen):
        assert checker.check(q).valid
        fixed = repair(q, kin, scene.canvas)
        after = checker.check(fixed.joints)
        assert after.valid, after.detail
        assert np.array_equal(fixed.pen_down, planned_pen)  # the planned pen state, read back from the heights
        assert fixed.report.steps_lifted == 0 and fixed.report.flickers == 0
        assert fixed.report.max_tip_correction_mm <= 0.15  # pen-down tips lie within IK tolerance of the surface


def _pressed(q: np.ndarray, pen: np.ndarray, kin: BatchKinematics, depth: float, seed: int) -> np.ndarray:
    """The trajectory with every pen-down tip ``depth`` into the canvas (pose kept) and joint noise."""
    tips, rot = kin.tip(q)
    down = np.flatnonzero(pen)
    targets = tips[down].copy()
    targets[:, 2] -= depth
    out = q.copy()
    out[down], err = solve_pose(kin, q[down], targets, rot[down], RepairConfig(), FEASIBLE_LOWER, FEASIBLE_UPPER)
    assert err.max() < 1e-5
    noise = np.random.default_rng(seed).normal(0.0, 1e-4, q.shape)  # ~0.1 mm at the tip
    return out + noise


def test_a_trajectory_pressed_3_mm_into_the_canvas_is_rejected_before_repair_and_accepted_after(planned, checker):
    joints, pen, scene, robot = planned
    kin = BatchKinematics(robot)
    for i in (0, 60, 130, 200):
        bad = _pressed(joints[i], pen[i], kin, 0.003, seed=i)
        before = checker.check(bad)
        assert not before.valid and before.reason == "pen_penetration", before.detail
        assert 2.5 < before.max_depth * 1e3 < 3.6
        fixed = repair(bad, kin, scene.canvas)
        after = checker.check(fixed.joints)
        assert after.valid, after.detail
        assert fixed.report.steps_projected >= pen[i].sum() * 0.99 and after.max_depth < 1e-4
        assert 2.5 < fixed.report.max_tip_correction_mm < 3.6


def test_repair_never_leaves_a_pen_up_tip_below_the_clearance(planned):
    """Transits pushed down towards the canvas (and one drawing lowered as a whole): after repair
    every pen-up tip is at least the clearance above what lies under it, and the tips that were
    higher did not move."""
    joints, pen, scene, robot = planned
    kin = BatchKinematics(robot)
    cfg = RepairConfig()
    surface = scene.canvas.center_xyz[2]
    for i in (5, 77, 150):
        q = joints[i]
        tips, rot = kin.tip(q)
        up = np.flatnonzero(~pen[i])
        targets = tips[up].copy()
        targets[:, 2] = np.maximum(surface + 0.019 - 0.02 * np.linspace(0, 1, len(up)), surface + 0.0005)
        low = q.copy()
        low[up], _ = solve_pose(kin, q[up], targets, rot[up], cfg, FEASIBLE_LOWER, FEASIBLE_UPPER)
        fixed = repair(low, kin, scene.canvas, cfg)
        assert fixed.report.steps_lifted > 0
        after, _ = kin.tip(fixed.joints)
        before, _ = kin.tip(low)
        over = (np.abs(after[:, :2] - np.array(scene.canvas.center_xyz[:2])) <= scene.canvas.size / 2).all(axis=1)
        height = after[:, 2] - np.where(over, surface, 0.0)
        pen_up = ~fixed.pen_down
        assert height[pen_up].min() >= cfg.clearance - 2 * cfg.ik_tolerance
        high = pen_up & (before[:, 2] - np.where(over, surface, 0.0) >= cfg.clearance)
        np.testing.assert_allclose(after[high], before[high], atol=1e-9)  # only the low ones moved


def test_repair_draws_with_a_given_pen_state_where_the_heights_would_leave_the_pen_up(planned):
    """A pen head's state (generate.py): a stroke floated 25 mm above the board is not drawn by the
    heights' reading (above pen_up_above), and is put on the board when the pen state says down."""
    joints, pen, scene, robot = planned
    kin = BatchKinematics(robot)
    cfg = RepairConfig()
    surface = scene.canvas.center_xyz[2]
    q = joints[5]
    tips, rot = kin.tip(q)
    down = np.flatnonzero(pen[5])
    targets = tips[down].copy()
    targets[:, 2] = surface + 0.025
    floated = q.copy()
    floated[down], _ = solve_pose(kin, q[down], targets, rot[down], cfg, FEASIBLE_LOWER, FEASIBLE_UPPER)
    by_height = repair(floated, kin, scene.canvas, cfg)
    assert not by_height.pen_down[down].any()
    given = repair(floated, kin, scene.canvas, cfg, pen_down=pen[5])
    assert np.array_equal(given.pen_down, pen[5])
    after, _ = kin.tip(given.joints)
    np.testing.assert_allclose(after[down, 2], surface, atol=2 * cfg.ik_tolerance)
    np.testing.assert_allclose(after[down, :2], tips[down, :2], atol=1e-3)  # x and y kept (to the IK's 1 mm)


def test_pen_state_hysteresis_holds_between_its_thresholds_and_merges_flickers():
    mm = 1e-3
    h = np.array([0, 0, 14, 0, 0, 16, 25, 30, 14, 30, 30, 11, 11, 11, 30], float) * mm
    down, flickers = pen_state_with_hysteresis(h, 12 * mm, 18 * mm, min_run=2)
    # 14 and 16 mm hold the pen down (not above 18); 14 mm after a lift holds it up (not below 12);
    # 11 mm puts it down again
    assert down.tolist() == [True] * 6 + [False] * 5 + [True] * 3 + [False]
    assert flickers == 0
    flicker = np.array([0, 0, 0, 25, 0, 0, 0, 30, 30, 30], float) * mm
    down, flickers = pen_state_with_hysteresis(flicker, 12 * mm, 18 * mm, min_run=2)
    assert down.tolist() == [True] * 7 + [False] * 3 and flickers == 1  # one step up does not split the stroke
    down, flickers = pen_state_with_hysteresis(flicker, 12 * mm, 18 * mm, min_run=1)
    assert down.tolist() == [True] * 3 + [False] + [True] * 3 + [False] * 3 and flickers == 0
    with pytest.raises(ValueError):
        pen_state_with_hysteresis(h, 20 * mm, 18 * mm, 2)


def test_spreading_keeps_every_joint_step_within_the_bound_and_the_ends_fixed():
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(0, 0.02, (512, 7)), axis=0)
    out, moved = spread_joint_steps(q, 0.25)
    assert moved == 0 and np.array_equal(out, q)  # nothing to spread: unchanged
    q[200:, 2] += 0.9  # one jump of 0.9 rad
    out, moved = spread_joint_steps(q, 0.24)
    assert np.abs(np.diff(out, axis=0)).max() <= 0.24 + 1e-12
    assert 3 <= moved <= 8 and np.array_equal(out[:190], q[:190]) and np.array_equal(out[210:], q[210:])


def test_solve_pose_puts_the_tip_on_target_and_keeps_the_orientation(planned):
    joints, _, _, robot = planned
    kin = BatchKinematics(robot)
    q = joints[3][::16]
    tips, rot = kin.tip(q)
    targets = tips + np.array([0.0, 0.0, -0.004])
    out, err = solve_pose(kin, q, targets, rot, RepairConfig(), FEASIBLE_LOWER, FEASIBLE_UPPER)
    new_tips, new_rot = kin.tip(out)
    assert err.max() < 1e-5 and np.abs(new_tips - targets).max() < 1e-5
    angle = np.arccos(np.clip((np.trace(new_rot @ rot.transpose(0, 2, 1), axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() < 1e-4  # the pen's tilt (and roll) kept
