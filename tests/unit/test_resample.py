from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.planning import resample as rs


def test_allocation_fills_exactly_n_max_with_minimums():
    n_s, n_t, n_v = rs.allocate(np.array([0.2, 0.0, 0.05]), np.array([1.0, 0.3, 0.2, 1.2]), np.array([5, 1, 0, 6]))
    assert 2 + 2 * 3 + n_s.sum() + n_t.sum() == rs.N_MAX and n_v.shape == (3, 2) and not n_v.any()
    assert (n_s >= 2).all() and (n_t >= [5, 1, 0, 6]).all()
    assert n_s[0] > n_s[2] > n_s[1]  # by length
    with pytest.raises(rs.ResampleError):
        rs.allocate(np.zeros(200), np.zeros(201), np.zeros(201, int))


def test_vertical_moves_get_steps_like_stroke_metres_of_their_length():
    strokes, transits, minimum = np.array([0.2, 0.024]), np.array([0.5, 0.4, 0.6]), np.zeros(3, int)
    n_s, n_t, n_v = rs.allocate(strokes, transits, minimum, vertical_length=0.024)
    assert 2 + 2 * 2 + n_s.sum() + n_t.sum() + n_v.sum() == rs.N_MAX
    # a 24 mm vertical move weighs what a 24 mm stroke does (2 of the stroke's samples are fixed)
    assert abs(n_v[0, 0] - (n_s[1] - 2)) <= 1 and abs(n_v[1, 1] - (n_s[1] - 2)) <= 1 and n_v.min() > 0


def test_vertical_fractions_run_from_the_lift_height_to_the_floor_evenly():
    lift, floor = 0.03, 0.006
    down = rs.vertical_fractions(4, lift, floor, descending=True)
    np.testing.assert_allclose(down * lift, [0.024, 0.018, 0.012, 0.006])  # the floor last, the lift height not
    np.testing.assert_allclose(rs.vertical_fractions(4, lift, floor, descending=False), down[::-1])
    assert rs.vertical_fractions(0, lift, floor, descending=True).shape == (0,)


def test_sample_stroke_keeps_end_points_and_corners():
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 0]], float)
    s = rs.sample_stroke(square, 21)
    assert len(s) == 21
    np.testing.assert_array_equal(s[0], square[0])
    np.testing.assert_array_equal(s[-1], square[-1])
    for v in square:
        assert np.isclose(s, v).all(axis=1).any()  # no corner is cut
    steps = np.linalg.norm(np.diff(s, axis=0), axis=1)
    assert steps.max() == pytest.approx(0.2)
    few = rs.sample_stroke(square, 3)
    np.testing.assert_array_equal(few[[0, -1]], square[[0, -1]])
    dot = rs.sample_stroke(np.zeros((2, 3)), 2)
    assert dot.shape == (2, 3)


def test_rdp_order_puts_the_farthest_vertex_first():
    pts = np.array([[0, 0], [1, 0.1], [2, 3.0], [3, 0.1], [4, 0]], float)
    order = rs.rdp_order(pts)
    assert list(order[:3]) == [0, 4, 2] and sorted(order) == list(range(5))


def test_sample_path_is_interior_and_even():
    path = np.array([[0.0] * 7, [1.0] * 7])
    inner = rs.sample_path(path, 4)
    np.testing.assert_allclose(inner[:, 0], [0.2, 0.4, 0.6, 0.8])
    assert rs.sample_path(path, 0).shape == (0, 7)
