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


def _canvas_targets(n, seed):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0.3, 0.7, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.0, 0.1, n)])


def test_compiled_ik_is_the_numpy_ik(panda):
    """The compiled solver (Cholesky) against the vectorised numpy one (LU). From the ready pose,
    as the builder starts: the same verdicts and the same joints to rounding, also where it
    fails (out of reach; 3 iterations). From random starts the iterations are chaotic (joint
    limits clip the steps), so rounding may lead them elsewhere: the verdicts agree, and what
    either calls converged is on its target with the pen down."""
    kin = kn.BatchKinematics(panda)
    settings = kn.IKSettings()
    targets = np.vstack([_canvas_targets(500, 5), [[1.5, 0.0, 0.0], [0.0, 0.0, -0.5]]])
    ready = np.repeat(rb.Q_READY[None], len(targets), 0)
    for iters in (500, 3):
        q1, ok1, err1 = kn.solve_ik(kin, targets, ready, settings, max_iterations=iters)
        q2, ok2, err2 = kn.solve_ik_numpy(kin, targets, ready, settings, max_iterations=iters)
        np.testing.assert_array_equal(ok1, ok2)
        np.testing.assert_allclose(q1, q2, atol=1e-12)
        np.testing.assert_allclose(err1, err2, atol=1e-12)
        assert not ok1[-2:].any()
    assert not ok1.any()  # 3 iterations from the ready pose are too few for any
    q0 = _random_q(len(targets), seed=6)
    q1, ok1, err1 = kn.solve_ik(kin, targets, q0, settings, max_iterations=500)
    q2, ok2, err2 = kn.solve_ik_numpy(kin, targets, q0, settings, max_iterations=500)
    assert 0.2 * len(targets) < ok1.sum() and abs(int(ok1.sum()) - int(ok2.sum())) <= 0.01 * len(targets)
    for q, ok in ((q1, ok1), (q2, ok2)):
        tip, R = kin.tip(q[ok])
        assert np.linalg.norm(tip - targets[ok], axis=1).max() <= settings.tolerance
        assert (R[:, 2, 2] < -np.cos(settings.axis_tolerance)).all()
        assert ((q >= rb.FEASIBLE_LOWER) & (q <= rb.FEASIBLE_UPPER)).all()


def test_compiled_ik_chains_are_lock_step_numpy_chains(panda):
    """solve_ik_chains = the lock-step loop the builder used to run: sample j of each chain from
    the last solution extrapolated by the step before, chains of unequal length."""
    kin = kn.BatchKinematics(panda)
    settings = kn.IKSettings()
    rng = np.random.default_rng(7)
    lengths = np.array([1, 2, 17, 40, 5])
    starts = _canvas_targets(len(lengths), 8)
    T = np.zeros((len(lengths), lengths.max(), 3))
    for c, n in enumerate(lengths):
        T[c, :n] = starts[c] + np.cumsum(rng.normal(0, 0.004, (n, 3)) * [1, 1, 0], axis=0)
    T[4, 3] += [0.0, 0.0, 0.6]  # a sample out of reach: that chain does not converge
    q0, _, _ = kn.solve_ik(kin, T[:, 0], np.repeat(rb.Q_READY[None], len(lengths), 0), settings, max_iterations=500)
    Q, ok = kn.solve_ik_chains(kin, T, lengths, q0, settings, max_iterations=30)
    for c, n in enumerate(lengths):
        q, prev, conv = q0[c:c + 1].copy(), q0[c:c + 1].copy(), True
        np.testing.assert_array_equal(Q[c, 0], q0[c])
        for j in range(1, n):
            guess = q + (q - prev) if j > 1 else q
            prev = q
            q, ok_j, _ = kn.solve_ik_numpy(kin, T[c, j:j + 1], guess, settings, max_iterations=30)
            conv &= bool(ok_j[0])
            np.testing.assert_allclose(Q[c, j], q[0], atol=1e-9)
        assert ok[c] == conv
        assert not Q[c, n:].any()
    assert ok[:4].all() and not ok[4]
    with pytest.raises(ValueError, match="chain lengths"):  # the kernel itself has no bounds checks
        kn.solve_ik_chains(kin, T, lengths + 1, q0, settings, max_iterations=30)
    with pytest.raises(ValueError, match="q0"):
        kn.solve_ik_chains(kin, T, lengths, q0[:-1], settings, max_iterations=30)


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
    fast = (model.violations(q) & 16) > 0  # compiled, with per-group-pair bounds
    assert brute.sum() > 50
    np.testing.assert_array_equal(fast, brute)


def test_compiled_sphere_checks_are_the_numpy_checks(panda):
    """Every rule's bit, state by state, compiled vs numpy, with a yawed obstacle box: random
    states (beyond the limits too) and states near the ready pose, over the canvas."""
    from trajectory_lib.planning.scene import BoxObstacle, SceneConfig, SphereCollisionModel

    model = SphereCollisionModel(panda, SceneConfig(obstacles=(BoxObstacle((0.3, 0.3, 0.3), (0.2, 0.1, 0.4), 0.5),)))
    rng = np.random.default_rng(9)
    q = np.vstack([rng.uniform(rb.FEASIBLE_LOWER - 0.1, rb.FEASIBLE_UPPER + 0.1, (6000, 7)),
                   rb.Q_READY + rng.normal(0, 0.3, (6000, 7))])
    compiled, reference = model.violations(q), model.violations_numpy(q)
    np.testing.assert_array_equal(compiled, reference)
    for bit in (1, 2, 4, 8, 16):  # every rule fires somewhere, and not everywhere
        assert 10 < ((compiled & bit) > 0).sum() < len(q) - 10, bit
    assert (compiled == 0).sum() > 1000
