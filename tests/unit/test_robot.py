"""Kinematics identities: Pinocchio FK = pybullet FK = batched numpy FK; IK lands on its target."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.robot import kinematics as kn
from trajectory_lib.robot import panda as rb
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.simulation.validator import ValidationConfig, validation_session


@pytest.fixture(scope="module")
def panda():
    return rb.PandaModel()


def _random_q(n, seed=0):
    return np.random.default_rng(seed).uniform(rb.FEASIBLE_LOWER, rb.FEASIBLE_UPPER, size=(n, 7))


def test_pinocchio_fk_equals_pybullet_fk(panda):
    scratch = panda.scratch()
    with validation_session(panda, SceneConfig(), ValidationConfig()) as sim:
        for q in _random_q(100):
            for frame in (rb.TIP_FRAME, rb.FLANGE_FRAME, "panda_link4"):
                p_pin, _ = scratch.frame_placement(q, frame)
                assert np.linalg.norm(p_pin - sim.world.link_position(q, frame)) < 1e-6


def test_batched_fk_and_jacobian_equal_pinocchio(panda):
    scratch, kin = panda.scratch(), kn.BatchKinematics(panda)
    Q = _random_q(50, seed=1)
    tips, Rs = kin.tip(Q)
    _, axes, J = kin.tip_and_jacobian(Q)
    for i, q in enumerate(Q):
        p, R = scratch.tip_pose(q)
        np.testing.assert_allclose(tips[i], p, atol=1e-12)
        np.testing.assert_allclose(Rs[i], R, atol=1e-12)
        np.testing.assert_allclose(axes[i], R[:, 2], atol=1e-12)
        np.testing.assert_allclose(J[i], scratch.tip_jacobian(q), atol=1e-12)


def test_jacobian_matches_finite_differences(panda):
    kin = kn.BatchKinematics(panda)
    q = _random_q(1, seed=2)
    _, _, J = kin.tip_and_jacobian(q)
    eps = 1e-7
    for j in range(7):
        dq = np.zeros((1, 7))
        dq[0, j] = eps
        fd = (kin.tip(q + dq)[0] - kin.tip(q - dq)[0]) / (2 * eps)
        np.testing.assert_allclose(J[0, :3, j], fd[0], atol=1e-6)


def test_ik_reaches_canvas_points_with_the_pen_vertical(panda):
    kin = kn.BatchKinematics(panda)
    rng = np.random.default_rng(3)
    targets = np.column_stack([rng.uniform(0.37, 0.63, 200), rng.uniform(-0.13, 0.13, 200), np.full(200, 0.005)])
    settings = kn.IKSettings()
    q, ok, err = kn.solve_ik(kin, targets, np.repeat(rb.Q_READY[None], 200, 0), settings, max_iterations=500)
    assert ok.all() and err.max() <= settings.tolerance
    tip, R = kin.tip(q)
    assert np.linalg.norm(tip - targets, axis=1).max() <= 1e-4
    assert (R[:, 2, 2] < -np.cos(settings.axis_tolerance)).all()  # pen axis straight down
    assert ((q >= rb.FEASIBLE_LOWER) & (q <= rb.FEASIBLE_UPPER)).all()


def test_ik_reports_unreachable_targets_instead_of_raising(panda):
    kin = kn.BatchKinematics(panda)
    q, ok, err = kn.solve_ik(kin, np.array([[1.5, 0.0, 0.0]]), rb.Q_READY[None], kn.IKSettings())
    assert not ok[0] and err[0] > 0.3


def test_limits_and_normalisation():
    assert (rb.FEASIBLE_LOWER >= rb.PAPER_LOWER).all() and (rb.FEASIBLE_UPPER <= rb.PAPER_UPPER).all()
    assert rb.FEASIBLE_UPPER[3] == pytest.approx(-0.0998) and rb.FEASIBLE_LOWER[3] == pytest.approx(-3.0718)
    q = _random_q(20, seed=4)
    np.testing.assert_allclose(rb.denormalise_joints(rb.normalise_joints(q)), q, atol=1e-12)
    x = rb.normalise_joints(q)
    assert (x >= 0).all() and (x <= 1).all()
    np.testing.assert_allclose(rb.normalise_joints(rb.PAPER_LOWER), 0)
    np.testing.assert_allclose(rb.normalise_joints(rb.PAPER_UPPER), 1)


def test_sphere_model_self_collision_equals_brute_force_over_all_sphere_pairs(panda):
    from trajectory_lib.robot.panda import FEASIBLE_LOWER, FEASIBLE_UPPER
    from trajectory_lib.planning.scene import _DISTAL, _PROXIMAL, SceneConfig, SphereCollisionModel

    model = SphereCollisionModel(panda, SceneConfig())
    rng = np.random.default_rng(3)
    q = np.vstack([rng.uniform(FEASIBLE_LOWER, FEASIBLE_UPPER, (1500, 7)), rb.Q_READY + rng.normal(0, 0.3, (1500, 7))])
    P = model.sphere_centres(q)
    a = np.nonzero(np.isin(model.group, list(_PROXIMAL)))[0]
    b = np.nonzero(np.isin(model.group, list(_DISTAL)))[0]
    d = np.linalg.norm(P[:, a, None] - P[:, None, b], axis=3)
    brute = (d < model.radii[a][:, None] + model.radii[b][None]).any(axis=(1, 2))
    fast = (model.violations(q) & 16) > 0  # chunked, with per-group-pair bounds
    assert brute.sum() > 50
    np.testing.assert_array_equal(fast, brute)
