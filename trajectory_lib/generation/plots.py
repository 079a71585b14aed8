"""The generated drawings on the canvas: feasible in one colour, rejected in another with the reason."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.generation.generate import RobotReady

CANVAS_HALF = CanvasConfig().size / 2  # m: every panel shows the whole (default) canvas
# The drawings of a figure are cells of one axes (canvas frame, seen from above, one canvas
# square a cell, canvas +x up): a grid of a hundred small axes took seconds to lay out and save.
CELL_GAP = 0.15  # of a canvas side, between cells
TITLE_ROOM = 0.2  # of a canvas side, above each cell for its title


def generated_on_canvas(ready: RobotReady, world_T_canvas: np.ndarray, title: str, out: str | os.PathLike[str],
                        columns: int = 8) -> Path:
    """Every drawing of one source on its canvas square, ``columns`` to a row."""
    n = len(ready.feasibility)
    cols = min(columns, max(n, 1))
    rows = max(1, -(-n // columns))
    fig, ax = _grid_figure(rows, cols, 1.9)
    for i, f in enumerate(ready.feasibility):
        _draw(ax, f, ready.timed[i] is not None, world_T_canvas, i // columns, i % columns, fontsize=7)
    ok = ready.n_feasible
    fig.suptitle(f"{title}: {ok}/{n} feasible (green; rejected in red with reason and step)", fontsize=9)
    return _save(fig, out, dpi=110)


def _grid_figure(rows: int, cols: int, inch: float) -> tuple[Any, Any]:
    """A figure of one axes holding ``rows`` x ``cols`` cells, ``inch`` wide a cell, framed by
    :func:`_grid_limits` (the figure's shape follows the cells', so no band is left empty)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    (x0, x1), (y0, y1) = _grid_limits(rows, cols)
    width = inch * cols
    height = width * (y1 - y0) / (x1 - x0)
    fig, ax = plt.subplots(figsize=(width, height + 0.4))
    fig.subplots_adjust(left=0, right=1, bottom=0, top=height / (height + 0.4))  # 0.4 in for the title
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_axis_off()
    return fig, ax


def _cell_origin(row: int, col: int, half_size: float) -> tuple[float, float]:
    """The centre of cell (row, col) in the axes' units."""
    side = 2 * half_size
    return col * side * (1 + CELL_GAP), -row * side * (1 + CELL_GAP + TITLE_ROOM)


def _grid_limits(rows: int, cols: int, half_size: float = CANVAS_HALF) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x, y) limits of the axes that hold ``rows`` x ``cols`` cells, with room for row 0's titles."""
    side = 2 * half_size
    x_last, y_last = _cell_origin(rows - 1, cols - 1, half_size)
    return ((-half_size - 0.05 * side, x_last + half_size + 0.05 * side),
            (y_last - half_size - 0.05 * side, half_size + TITLE_ROOM * side))


def _draw(ax, f, ok: bool, world_T_canvas: np.ndarray, row: int, col: int, fontsize: int,
          half_size: float = CANVAS_HALF) -> None:
    """One drawing in its cell: the whole canvas square framed green if feasible, else red with
    the reason; pen-down path solid, pen-up moves dotted."""
    from matplotlib.patches import Rectangle

    cx, cy = _cell_origin(row, col, half_size)
    R, t = world_T_canvas[:3, :3], world_T_canvas[:3, 3]
    tips = f.tips if np.isfinite(f.tips).all() else np.zeros((0, 3))
    p = (tips - t) @ R
    colour = "tab:green" if ok else "tab:red"
    down = np.where(f.pen_down[:, None], p, np.nan) if len(p) else p
    up = np.where(~f.pen_down[:, None], p, np.nan) if len(p) else p
    frame = ax.add_patch(Rectangle((cx - half_size, cy - half_size), 2 * half_size, 2 * half_size, fill=False,
                                   lw=0.8, edgecolor=colour))
    for line in (*ax.plot(cx - up[:, 1], cy + up[:, 0], ":", color="0.6", lw=0.6),
                 *ax.plot(cx - down[:, 1], cy + down[:, 0], "-", color=colour, lw=1.0)):
        line.set_clip_path(frame)  # a path off the canvas stays in its own cell, as on its own axes before
    reason = f"{f.reason} @ {f.step}" if not f.valid else "timing_failed"
    ax.text(cx, cy + half_size * 1.08, "feasible" if ok else reason, ha="center", va="bottom", fontsize=fontsize,
            color=colour, clip_on=False)


def feasibility_grid(readies: list[tuple[str, RobotReady]], world_T_canvas: np.ndarray, title: str,
                     out: str | os.PathLike[str]) -> Path:
    """One row per task, one column per drawing: the pen-down path in green (feasible) or red
    (rejected, with the reason), pen-up moves dotted; the task's rate at the row's start."""
    cols = max(len(r.feasibility) for _, r in readies)
    fig, ax = _grid_figure(len(readies), cols, 1.3)
    for row, (task, ready) in enumerate(readies):
        for i, f in enumerate(ready.feasibility):
            _draw(ax, f, ready.timed[i] is not None, world_T_canvas, row, i, fontsize=6)
        x, y = _cell_origin(row, 0, CANVAS_HALF)
        ax.text(x - CANVAS_HALF * 1.15, y, f"{task}\n{ready.n_feasible}/{len(ready.feasibility)}", ha="right",
                va="center", fontsize=8)
    ok = sum(r.n_feasible for _, r in readies)
    n = sum(len(r.feasibility) for _, r in readies)
    fig.suptitle(f"{title}: {ok}/{n} feasible (green; rejected in red with reason)", fontsize=9)
    return _save(fig, out, dpi=100)


def _save(fig, out: str | os.PathLike[str], dpi: int) -> Path:
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return out


def raster_mosaic(drawings: dict, tasks: list[str], sources: list[str], per_source: int
                  ) -> tuple[np.ndarray, dict[str, int]]:
    """The first ``per_source`` rasters of each task (rows) and source (blocks of columns) tiled
    into one image; and its layout in pixels: ``size`` (a raster's side), ``gap`` (between
    drawings and rows), ``rate_w`` (a column before each block for the task's rate),
    ``block_w``, ``block_gap``. Drawing i of task k of the b-th source starts at row
    k (size + gap), column b (block_w + block_gap) + rate_w + i (size + gap)."""
    size = next(iter(drawings.values())).rasters.shape[-1] if drawings else 32
    gap, rate_w, block_gap = size // 5, size, size // 2
    block_w = rate_w + per_source * (size + gap)
    width = max(len(sources) * (block_w + block_gap) - block_gap, 1)
    height = max(len(tasks) * (size + gap) - gap, 1)
    mosaic = np.zeros((height, width), np.float32)
    for b, source in enumerate(sources):
        d = drawings[source]
        for k in range(len(tasks)):
            for i, img in enumerate(d.rasters[d.label == k][:per_source]):
                r, c = k * (size + gap), b * (block_w + block_gap) + rate_w + i * (size + gap)
                mosaic[r:r + size, c:c + size] = img
    return mosaic, {"size": size, "gap": gap, "rate_w": rate_w, "block_w": block_w, "block_gap": block_gap}


def samples_beside_real(drawings: dict, tasks: list[str], sources: list[str], rows: list[dict], title: str,
                        out: str | os.PathLike[str], per_source: int = 6) -> Path:
    """One row per task; for each source a block of its first ``per_source`` drawings as the
    recogniser sees them (pen-down rasters), headed by the source and, per row, the task's
    recognised rate. ``drawings``: source -> evaluation/generation_quality.py Drawn.

    The rasters are tiled into one image on one axes (:func:`raster_mosaic`; data units are
    raster pixels): a grid of a few hundred small axes took 8 s to lay out and save, this 0.7 s."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rate = {(r["source"], r["task"]): r["recognised"] for r in rows}
    sources = [s for s in sources if s in drawings]
    mosaic, at = raster_mosaic(drawings, tasks, sources, per_source)
    height, width = mosaic.shape
    fig, ax = plt.subplots(figsize=(width / 52 + 1.2, height / 52 + 0.8))
    for b, source in enumerate(sources):
        x0 = b * (at["block_w"] + at["block_gap"])
        for k, task in enumerate(tasks):
            r = rate.get((source, task))
            if r is not None:
                ax.text(x0 + at["rate_w"] - 3, k * (at["size"] + at["gap"]) + at["size"] / 2, f"{100 * r:.0f}%",
                        ha="right", va="center", fontsize=6, color="tab:blue")
        ax.text(x0 + at["rate_w"], -3, f"{source} ({100 * rate.get((source, 'all'), float('nan')):.0f}% recognised)",
                ha="left", va="bottom", fontsize=7)
    for k, task in enumerate(tasks):
        ax.text(-3, k * (at["size"] + at["gap"]) + at["size"] / 2, task, ha="right", va="center", fontsize=8)
    ax.imshow(mosaic, cmap="gray_r", vmin=0, vmax=1, interpolation="nearest", extent=(0, width, height, 0))
    ax.set_axis_off()
    fig.suptitle(title, fontsize=9)
    return _save(fig, out, dpi=110)
