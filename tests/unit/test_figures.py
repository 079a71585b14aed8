"""The figures that tile many drawings onto one axes put each drawing where its row and column say."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trajectory_lib.generation.plots import _cell_origin, raster_mosaic


@dataclass(frozen=True)
class Drawn:  # the two fields of evaluation/generation_quality.py Drawn that the mosaic reads
    rasters: np.ndarray
    label: np.ndarray


def test_the_mosaic_holds_every_shown_raster_at_its_task_row_and_source_block():
    rng = np.random.default_rng(0)
    tasks, per_source = ["apple", "ant", "crab"], 4
    drawings = {s: Drawn(rng.random((3 * 6, 32, 32)).astype(np.float32), np.repeat(np.arange(3), 6))
                for s in ("real-test", "parzen")}
    mosaic, at = raster_mosaic(drawings, tasks, ["real-test", "parzen"], per_source)
    size, gap = at["size"], at["gap"]
    for b, source in enumerate(("real-test", "parzen")):
        d = drawings[source]
        for k in range(len(tasks)):
            mine = d.rasters[d.label == k]
            for i in range(per_source):
                r, c = k * (size + gap), b * (at["block_w"] + at["block_gap"]) + at["rate_w"] + i * (size + gap)
                assert np.array_equal(mosaic[r:r + size, c:c + size], mine[i])
    # nothing else is inked: the tiles hold all the mass
    shown = sum(float(drawings[s].rasters[drawings[s].label == k][:per_source].sum())
                for s in drawings for k in range(len(tasks)))
    assert np.isclose(float(mosaic.sum()), shown, rtol=1e-5)


def test_a_drawing_lands_in_its_cell_canvas_x_up_and_clipped_to_it():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from types import SimpleNamespace

    from trajectory_lib.core.config import CanvasConfig
    from trajectory_lib.generation.plots import CANVAS_HALF, _draw
    from trajectory_lib.sketches.canvas import world_T_canvas

    T = world_T_canvas(CanvasConfig())
    canvas = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.1, -0.05, 0.0], [0.4, 0.0, 0.0]])  # the last off the canvas
    f = SimpleNamespace(tips=canvas @ T[:3, :3].T + T[:3, 3], pen_down=np.ones(4, bool), valid=True, reason="", step=0)
    fig, ax = plt.subplots()
    _draw(ax, f, True, T, row=1, col=2, fontsize=6)
    cx, cy = _cell_origin(1, 2, CANVAS_HALF)
    line = ax.lines[-1]  # pen down
    x, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
    assert np.allclose([x[0], y[0]], [cx, cy])  # the canvas centre at the cell's centre
    assert y[1] > y[0] and np.isclose(x[1], x[0])  # canvas +x is up
    assert x[2] > x[1]  # canvas -y is right (Quick, Draw!'s right)
    # the off-canvas point is cut at the cell's frame (a Rectangle clips as a box, in display units)
    frame = ax.patches[-1].get_window_extent()
    assert line.get_clip_on() and np.allclose(line.get_clip_box().extents, frame.extents)
    plt.close(fig)
