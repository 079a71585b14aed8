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


def test_grid_cells_do_not_overlap():
    half = 0.15
    centres = [_cell_origin(r, c, half) for r in range(3) for c in range(4)]
    for i, (x, y) in enumerate(centres):
        for (u, v) in centres[i + 1:]:
            assert abs(x - u) >= 2 * half or abs(y - v) >= 2 * half
