"""Stroke scaling identities on real drawings."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.sketches import canvas as cv
from trajectory_lib.core.config import CanvasConfig, PenConfig
from trajectory_lib.sketches.quickdraw import read_drawings, ingest_file


@pytest.fixture(scope="module")
def drawings(sample_dir, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("canvas")
    ingest_file(sample_dir / "simplified" / "crab.ndjson", "simplified", "crab",
                drawings_out=tmp / "d.ndjson", quarantine_out=tmp / "q.jsonl")
    return list(read_drawings(tmp / "d.ndjson"))


def test_waypoints_stay_on_canvas_densified_and_keep_vertices(drawings):
    canvas, pen = CanvasConfig(), PenConfig()
    T = cv.world_T_canvas(canvas)
    for d in drawings:
        w = cv.drawing_waypoints(d.strokes, canvas, pen)
        down = w.points[w.pen_down]
        local = (down - T[:3, 3]) @ T[:3, :3]
        half = canvas.size / 2 - canvas.margin
        assert np.abs(local[:, :2]).max() <= half + 1e-12
        assert np.allclose(local[:, 2], 0)
        # the larger extent fills the usable square exactly (aspect kept, uniform scale)
        assert np.ptp(local[:, :2], axis=0).max() == pytest.approx(2 * half)
        for k, stroke in enumerate(d.strokes):
            pts = w.points[(w.stroke == k)]
            steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            assert steps.max() <= pen.max_spacing + 1e-12 and len(pts) >= 2
        up = w.points[~w.pen_down]
        assert np.allclose(up[:, 2], canvas.center_xyz[2] + pen.lift_height)
        assert (w.stroke[~w.pen_down] == -1).all()
        assert len(up) == 2 * len(d.strokes)


def test_uniform_scale_keeps_aspect_ratio(drawings):
    canvas = CanvasConfig()
    for d in drawings:
        xy = np.concatenate(cv.strokes_to_canvas_xy(d.strokes, canvas))
        src = np.concatenate(d.strokes)
        # image (width, height) -> canvas (-y extent, x extent)
        assert np.ptp(xy[:, 1]) / np.ptp(xy[:, 0]) == pytest.approx(np.ptp(src[:, 0]) / np.ptp(src[:, 1]))


def test_image_up_maps_to_world_plus_x_and_right_to_minus_y():
    strokes = [np.array([[0.0, 255.0], [0.0, 0.0]])]  # bottom-left -> top-left of the image
    xy = cv.strokes_to_canvas_xy(strokes, CanvasConfig())[0]
    assert xy[1, 0] > xy[0, 0] and xy[0, 1] == xy[1, 1]
    right = cv.strokes_to_canvas_xy([np.array([[0.0, 0.0], [255.0, 0.0]])], CanvasConfig())[0]
    assert right[1, 1] < right[0, 1]


def test_world_T_canvas_is_a_rigid_transform_with_yaw():
    T = cv.world_T_canvas(CanvasConfig(center_xyz=(0.45, 0.1, 0.01), yaw=np.pi / 2))
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.45, 0.1, 0.01])


def test_densify_identities():
    pts = np.array([[0.0, 0.0], [0.01, 0.0], [0.01, 0.0105]])
    dense = cv.densify(pts, 0.003)
    assert np.linalg.norm(np.diff(dense, axis=0), axis=1).max() <= 0.003 + 1e-12
    for p in pts:
        assert np.isclose(dense, p).all(axis=1).any()
    np.testing.assert_array_equal(cv.densify(pts[:1], 0.003), np.repeat(pts[:1], 2, axis=0))


def _densify_one_segment_at_a_time(points, max_spacing):
    """The plain reading of densify: each segment cut into equal parts, then the last vertex."""
    if len(points) < 2:
        return np.repeat(points, 2, axis=0), np.ones(2, bool)
    parts, vertex = [], []
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / max_spacing)))
        parts += [a + (k / n) * (b - a) for k in range(n)]
        vertex += [True] + [False] * (n - 1)
    return np.array(parts + [points[-1]]), np.array(vertex + [True])


def test_densifying_all_strokes_at_once_equals_one_segment_at_a_time():
    rng = np.random.default_rng(3)
    strokes = [rng.uniform(-0.1, 0.1, (n, 2)) for n in (1, 2, 7, 1, 30, 3)]
    strokes.append(np.array([[0.02, 0.02], [0.02, 0.02], [0.05, 0.02]]))  # a repeated vertex: a zero-length segment
    dense, vertex, per_stroke = cv.densify_strokes(strokes, 0.003)
    at = 0
    for s, n in zip(strokes, per_stroke):
        ref, ref_vertex = _densify_one_segment_at_a_time(s, 0.003)
        np.testing.assert_array_equal(dense[at:at + n], ref)  # the same numbers, bit for bit
        np.testing.assert_array_equal(vertex[at:at + n], ref_vertex)
        at += n
    assert at == len(dense) == len(vertex)


def test_drawing_waypoints_hover_stroke_lift_per_stroke(drawings):
    pen = PenConfig()
    w = cv.drawing_waypoints(drawings[0].strokes, CanvasConfig(), pen)
    down = np.flatnonzero(w.pen_down)
    for k in range(len(drawings[0].strokes)):
        rows = np.flatnonzero(w.stroke == k)
        assert (np.diff(rows) == 1).all() and set(rows) <= set(down)
        hover, lift = w.points[rows[0] - 1], w.points[rows[-1] + 1]
        np.testing.assert_allclose(hover - w.points[rows[0]], [0, 0, pen.lift_height], atol=1e-15)
        np.testing.assert_allclose(lift - w.points[rows[-1]], [0, 0, pen.lift_height], atol=1e-15)
        assert not w.pen_down[rows[0] - 1] and not w.pen_down[rows[-1] + 1]
        assert w.vertex[rows[0]] and w.vertex[rows[-1]]
    assert len(w.points) == len(down) + 2 * len(drawings[0].strokes)


def test_waypoint_set_round_trip(drawings, tmp_path):
    ws = cv.build_waypoint_set(drawings, 3, CanvasConfig(), PenConfig())
    cv.save_waypoint_set(ws, tmp_path / "w.npz")
    back = cv.load_waypoint_set(tmp_path / "w.npz")
    assert len(back) == len(drawings) and (back.label == 3).all()
    for i in (0, len(back) - 1):
        np.testing.assert_array_equal(back.drawing(i).points, ws.drawing(i).points)
    assert list(back.key_id) == [d.key_id for d in drawings]
