"""ISO 9283 characteristics by identities and hand-checked cases (trajectory_lib/metrics/iso9283.py)."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.metrics import iso9283 as iso

RNG = np.random.default_rng(7)


def _line(L: int = 200, length: float = 0.2) -> np.ndarray:
    """A straight commanded path at constant speed."""
    t = np.linspace(0.0, 1.0, L)
    return np.stack([0.4 + length * t, 0.05 * t, np.full(L, 0.01)], axis=1)


def test_identical_samples_have_zero_repeatability_and_accuracy_equal_to_the_offset():
    commanded = RNG.normal(size=(50, 3))
    offset = np.array([0.003, -0.004, 0.0])  # 5 mm
    attained = np.repeat((commanded + offset)[None], 30, axis=0)
    np.testing.assert_allclose(iso.pose_repeatability(attained), 0.0, atol=1e-12)
    np.testing.assert_allclose(iso.pose_accuracy(attained, commanded), 0.005, atol=1e-12)
    angles = np.repeat(np.full((1, 50), 0.2), 30, axis=0)
    np.testing.assert_allclose(iso.orientation_repeatability(angles), 0.0, atol=1e-12)


def test_a_translation_of_every_sample_moves_accuracy_by_it_and_leaves_repeatability():
    commanded = np.zeros((20, 3))
    spread = RNG.normal(scale=0.002, size=(30, 20, 3))
    spread -= spread.mean(axis=0)  # barycentre exactly on the command
    shift = np.array([0.01, 0.02, -0.02])  # |shift| = 0.03
    np.testing.assert_allclose(iso.pose_accuracy(spread + shift, commanded), 0.03, atol=1e-12)
    np.testing.assert_allclose(iso.pose_repeatability(spread + shift), iso.pose_repeatability(spread), atol=1e-12)


def test_pose_repeatability_by_hand():
    # four samples on a circle of radius 1 mm about the barycentre: l_j = 1 mm each, S_l = 0
    attained = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)[:, None, :] * 1e-3
    assert iso.pose_repeatability(attained)[0] == pytest.approx(1e-3)
    # two samples: l = (1, 1) mm -> mean 1 mm, S 0; three collinear at -1, 0, 2 mm: barycentre 1/3
    a = np.array([[-1.0], [0.0], [2.0]]) * 1e-3
    pts = np.concatenate([a, np.zeros((3, 2))], axis=1)[:, None, :]
    l = np.abs(a[:, 0] - a[:, 0].mean())
    assert iso.pose_repeatability(pts)[0] == pytest.approx(l.mean() + 3 * l.std(ddof=1))
    with pytest.raises(ValueError, match="at least 2"):
        iso.pose_repeatability(pts[:1])


def test_orientation_on_a_known_tilt():
    theta = 0.05
    # the pen points down (-z) tilted by theta towards +x (a rotation about y): beta = theta, gamma = 0
    axis = np.array([np.sin(theta), 0.0, -np.cos(theta)])
    beta, gamma = iso.pen_tilt_angles(axis[None])
    assert beta[0] == pytest.approx(theta) and gamma[0] == pytest.approx(0.0, abs=1e-15)
    # the same tilt towards +y is gamma; a canvas yawed by 90 degrees swaps them
    b2, g2 = iso.pen_tilt_angles(np.array([[0.0, np.sin(theta), -np.cos(theta)]]))
    assert b2[0] == pytest.approx(0.0, abs=1e-15) and g2[0] == pytest.approx(theta)
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # world_R_canvas
    b3, g3 = iso.pen_tilt_angles(axis[None], canvas_R_world=yaw.T)
    assert b3[0] == pytest.approx(0.0, abs=1e-15) and g3[0] == pytest.approx(-theta)
    # accuracy of samples all tilted by theta against a vertical command: AP_beta = theta
    att = np.full((30, 5), theta)
    np.testing.assert_allclose(iso.orientation_accuracy(att, np.zeros(5)), theta)
    # angles either side of +-pi: the difference wraps, no 2 pi error
    np.testing.assert_allclose(iso.orientation_accuracy(np.full((2, 1), -np.pi + 0.01), np.array([np.pi - 0.01])),
                               0.02, atol=1e-12)


def test_geometric_pairing_equals_time_step_pairing_on_a_constant_speed_line():
    commanded = _line()
    # every attained path: the line shifted perpendicular to it (any direction), same timing
    t = commanded[1] - commanded[0]
    t /= np.linalg.norm(t)
    perp = RNG.normal(size=(10, 3))
    perp -= (perp @ t)[:, None] * t
    attained = commanded[None] + 0.01 * perp[:, None, :]
    geo = iso.path_geometric(attained, commanded)
    ts = iso.path_by_time_step(attained, commanded)
    assert geo["time_step_fraction"] == pytest.approx(0.0, abs=1e-3)
    assert geo["accuracy"] == pytest.approx(ts["accuracy"], rel=1e-9)
    assert geo["repeatability"] == pytest.approx(ts["repeatability"], rel=1e-9)


def test_geometric_pairing_ignores_a_timing_lag_that_time_step_pairing_counts():
    commanded = _line(L=200)
    lagged = np.concatenate([np.repeat(commanded[:1], 5, axis=0), commanded[:-5]])  # 5 steps late
    attained = np.repeat(lagged[None], 3, axis=0)
    ts = iso.path_by_time_step(attained, commanded)
    geo = iso.path_geometric(attained, commanded)
    assert ts["accuracy"] > 0.005  # 5 steps of ~1 mm
    # every plane the late path reaches pairs it exactly with the command; the last 5 it never
    # reaches fall back to time-step pairing
    assert geo["time_step_fraction"] == pytest.approx(5 / 200)
    pts, crossed = iso.plane_crossings(attained, commanded)
    assert crossed[:, :-5].all() and not crossed[:, -5:].any()
    np.testing.assert_allclose(pts[:, :-5], np.repeat(commanded[None, :-5], 3, axis=0), atol=1e-12)


def _brute_crossings(att: np.ndarray, cmd: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    L = len(cmd)
    T = iso.path_tangents(cmd)
    out, crossed = att.copy(), np.zeros(att.shape[:2], bool)
    for p in range(len(att)):
        for i in range(L):
            best = None
            for j in range(max(0, i - window), min(L - 1, i + window)):
                s0, s1 = (att[p, j] - cmd[i]) @ T[i], (att[p, j + 1] - cmd[i]) @ T[i]
                if s0 * s1 <= 0 and s0 != s1:
                    pt = att[p, j] + s0 / (s0 - s1) * (att[p, j + 1] - att[p, j])
                    d = np.sum((pt - cmd[i]) ** 2)
                    if best is None or d < best[0]:
                        best = (d, pt)
            if best is not None:
                out[p, i], crossed[p, i] = best[1], True
    return out, crossed


def test_plane_crossings_equal_a_plain_loop_on_wiggly_paths():
    cmd = np.cumsum(RNG.normal(scale=0.003, size=(60, 3)), axis=0)
    att = cmd[None] + RNG.normal(scale=0.002, size=(3, 60, 3))
    pts, crossed = iso.plane_crossings(att, cmd, window=8)
    ref_pts, ref_crossed = _brute_crossings(att, cmd, window=8)
    assert (crossed == ref_crossed).all() and crossed.mean() > 0.5
    np.testing.assert_allclose(pts, ref_pts, atol=1e-12)


def test_tangents_of_a_dwelling_path_come_from_the_nearest_moving_step():
    cmd = np.concatenate([np.zeros((5, 3)), _line(20)])
    cmd[5:] -= cmd[5]
    t = iso.path_tangents(cmd)
    assert np.allclose(np.linalg.norm(t[4:], axis=1), 1.0)
    assert np.allclose(iso.path_tangents(np.zeros((4, 3))), 0.0)


def test_the_catalog_evaluate_section_parses_and_bad_values_are_one_line_errors():
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.core.config import ConfigError
    from trajectory_lib.evaluation.config import EvalConfig

    cfg = EvalConfig.from_dict(Catalog.load().evaluate_defaults)
    assert (cfg.commands_per_task, cfg.pose_samples, cfg.path_samples, cfg.split) == (10, 30, 10, "test")
    assert cfg.conditions == ("clean", "gaussian", "uniform") and cfg.gaussian_variance == 0.01
    for bad, match in (({"pose_samples": 1}, "pose_samples"), ({"split": "dev"}, "split"),
                       ({"conditions": ["gaussian"]}, "clean"), ({"sample": 3}, "unknown evaluate keys")):
        with pytest.raises(ConfigError, match=match):
            EvalConfig.from_dict(bad)
