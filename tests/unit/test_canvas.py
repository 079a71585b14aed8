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


def test_waypoint_set_round_trip(drawings, tmp_path):
    ws = cv.build_waypoint_set(drawings, 3, CanvasConfig(), PenConfig())
    cv.save_waypoint_set(ws, tmp_path / "w.npz")
    back = cv.load_waypoint_set(tmp_path / "w.npz")
    assert len(back) == len(drawings) and (back.label == 3).all()
    for i in (0, len(back) - 1):
        np.testing.assert_array_equal(back.drawing(i).points, ws.drawing(i).points)
    assert list(back.key_id) == [d.key_id for d in drawings]
