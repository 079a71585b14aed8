from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.planning import resample as rs


def test_allocation_fills_exactly_n_max_with_minimums():
    n_s, n_t = rs.allocate(np.array([0.2, 0.0, 0.05]), np.array([1.0, 0.3, 0.2, 1.2]), np.array([5, 1, 0, 6]))
    assert 2 + 2 * 3 + n_s.sum() + n_t.sum() == rs.N_MAX
    assert (n_s >= 2).all() and (n_t >= [5, 1, 0, 6]).all()
    assert n_s[0] > n_s[2] > n_s[1]  # by length
    with pytest.raises(rs.ResampleError):
        rs.allocate(np.zeros(200), np.zeros(201), np.zeros(201, int))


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
