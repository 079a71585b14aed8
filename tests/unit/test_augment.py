"""Drawing-level augmentation: similarity copies stay on the canvas, keep their shape, and follow
their source drawing's split; stretched copies change it within their bound; the evaluation never
commands a copy."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.core.config import CanvasConfig, ConfigError, PenConfig, RunConfig
from trajectory_lib.dataset.shards import split_of
from trajectory_lib.sketches.canvas import (build_waypoint_set, is_augmented, similarity_copies, source_key,
                                            strokes_to_canvas_xy)
from trajectory_lib.sketches.quickdraw import Drawing

CANVAS = CanvasConfig()


def _drawing(key: str = "5123") -> Drawing:
    strokes = [np.array([[0, 0], [255, 10], [200, 255]], float), np.array([[40, 40], [90, 120]], float)]
    return Drawing(key_id=key, word="cat", countrycode="US", recognized=True, strokes=strokes)


def test_copies_are_similarities_inside_the_margin_and_deterministic():
    xy = strokes_to_canvas_xy(_drawing().strokes, CANVAS)
    copies = similarity_copies(xy, "5123", 20, CANVAS, rotation_deg=10.0, scale=(0.75, 1.0))
    half = CANVAS.size / 2 - CANVAS.margin
    src = np.concatenate(xy)
    d_src = np.linalg.norm(src[:, None] - src[None], axis=-1)
    for c in copies:
        pts = np.concatenate(c)
        assert np.abs(pts).max() <= half + 1e-12  # inside the margin
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        ratio = d[d_src > 0] / d_src[d_src > 0]
        assert np.ptp(ratio) < 1e-9 and 0.75 * 0.7 <= ratio[0] <= 1.0  # one scale: a similarity
    again = similarity_copies(xy, "5123", 20, CANVAS, 10.0, (0.75, 1.0))
    assert all(np.array_equal(a, b) for ca, cb in zip(copies, again) for a, b in zip(ca, cb))
    other = similarity_copies(xy, "5124", 1, CANVAS, 10.0, (0.75, 1.0))
    assert not np.array_equal(other[0][0], copies[0][0])


def test_stretched_copies_scale_the_rotated_axes_apart_and_zero_stretch_is_the_similarity():
    xy = strokes_to_canvas_xy(_drawing().strokes, CANVAS)
    plain = similarity_copies(xy, "5123", 20, CANVAS, 10.0, (0.75, 1.0))
    zero = similarity_copies(xy, "5123", 20, CANVAS, 10.0, (0.75, 1.0), stretch=0.0)
    assert all(np.array_equal(a, b) for ca, cb in zip(plain, zero) for a, b in zip(ca, cb))
    stretched = similarity_copies(xy, "5123", 20, CANVAS, 10.0, (0.75, 1.0), stretch=0.2)
    half = CANVAS.size / 2 - CANVAS.margin
    src = np.concatenate(xy)
    d_src = np.linalg.norm(src[:, None] - src[None], axis=-1)
    spreads = []
    for c in stretched:
        pts = np.concatenate(c)
        assert np.abs(pts).max() <= half + 1e-12  # still inside the margin
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        ratio = d[d_src > 0] / d_src[d_src > 0]
        spreads.append(ratio.max() / ratio.min())
        # the extreme distance ratios of an affine map are its singular values: 1 +- a bounds them
        assert spreads[-1] <= 1.2 / 0.8 + 1e-9
    assert min(spreads) > 1.001  # not a similarity: lengths scale by direction


def test_waypoint_set_holds_originals_and_copies_with_their_keys():
    ws = build_waypoint_set([_drawing("11"), _drawing("12")], 3, CANVAS, PenConfig(), augment=2)
    assert list(ws.key_id) == ["11", "11~a1", "11~a2", "12", "12~a1", "12~a2"] and len(ws) == 6
    assert [is_augmented(k) for k in ws.key_id] == [False, True, True, False, True, True]
    assert {source_key(k) for k in ws.key_id} == {"11", "12"}
    plain = build_waypoint_set([_drawing("11")], 3, CANVAS, PenConfig())
    assert np.array_equal(plain.points, ws.drawing(0).points)  # the original is unchanged by augmenting
    assert not np.allclose(ws.drawing(1).points[:3], ws.drawing(0).points[:3])


def test_copies_take_their_source_drawings_split():
    keys = [str(k) for k in range(4000, 4400)]
    fractions = {"train": 0.8, "val": 0.1, "test": 0.1}
    base = split_of(keys, fractions)
    for j in (1, 7):
        assert np.array_equal(split_of([f"{k}~a{j}" for k in keys], fractions), base)
    assert set(base) == {0, 1, 2}


def test_augment_settings_are_checked():
    assert RunConfig().ingest.augment == 0
    with pytest.raises(ConfigError, match=r"run.ingest.augment = -1"):
        RunConfig.from_dict({"ingest": {"augment": -1}})
    with pytest.raises(ConfigError, match=r"run.ingest.augment_scale = \[0.9, 0.5\]"):
        RunConfig.from_dict({"ingest": {"augment_scale": [0.9, 0.5]}})
    with pytest.raises(ConfigError, match=r"run.ingest.augment_stretch = 0.7"):
        RunConfig.from_dict({"ingest": {"augment_stretch": 0.7}})
