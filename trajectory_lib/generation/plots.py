"""The generated drawings on the canvas: feasible in one colour, rejected in another with the reason."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.generation.generate import RobotReady

CANVAS_HALF = CanvasConfig().size / 2  # m: every panel shows the whole (default) canvas


def generated_on_canvas(ready: RobotReady, world_T_canvas: np.ndarray, title: str, out: str | os.PathLike[str],
                        columns: int = 8) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(ready.feasibility)
    rows = max(1, -(-n // columns))
    fig, axes = plt.subplots(rows, min(columns, max(n, 1)), figsize=(1.9 * min(columns, max(n, 1)), 2.1 * rows),
                             squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, f in enumerate(ready.feasibility):
        _draw(axes.ravel()[i], f, ready.timed[i] is not None, world_T_canvas, fontsize=7)
    ok = ready.n_feasible
    fig.suptitle(f"{title}: {ok}/{n} feasible (green; rejected in red with reason and step)", fontsize=9)
    return _save(fig, out, dpi=110)


def _draw(ax, f, ok: bool, world_T_canvas: np.ndarray, fontsize: int, half_size: float = CANVAS_HALF) -> None:
    """One drawing on the canvas (canvas frame, seen from above, the whole canvas square): green
    if feasible, else red."""
    R, t = world_T_canvas[:3, :3], world_T_canvas[:3, 3]
    tips = f.tips if np.isfinite(f.tips).all() else np.zeros((0, 3))
    p = (tips - t) @ R
    colour = "tab:green" if ok else "tab:red"
    down = np.where(f.pen_down[:, None], p, np.nan) if len(p) else p
    up = np.where(~f.pen_down[:, None], p, np.nan) if len(p) else p
    ax.plot(-up[:, 1], up[:, 0], ":", color="0.6", lw=0.6)
    ax.plot(-down[:, 1], down[:, 0], "-", color=colour, lw=1.0)
    ax.set_aspect("equal")
    ax.set_xlim(-half_size, half_size)
    ax.set_ylim(-half_size, half_size)
    ax.set_axis_on()
    ax.set_xticks([])
    ax.set_yticks([])
    for side in ax.spines.values():
        side.set_color(colour)
    reason = f"{f.reason} @ {f.step}" if not f.valid else "timing_failed"
    ax.set_title("feasible" if ok else reason, fontsize=fontsize, color=colour)


def feasibility_grid(readies: list[tuple[str, RobotReady]], world_T_canvas: np.ndarray, title: str,
                     out: str | os.PathLike[str]) -> Path:
    """One row per task, one column per drawing: the pen-down path in green (feasible) or red
    (rejected, with the reason), pen-up moves dotted; the task's rate at the row's start."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = max(len(r.feasibility) for _, r in readies)
    fig, axes = plt.subplots(len(readies), cols, figsize=(1.3 * cols + 0.8, 1.45 * len(readies)), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for row, (task, ready) in enumerate(readies):
        for i, f in enumerate(ready.feasibility):
            _draw(axes[row, i], f, ready.timed[i] is not None, world_T_canvas, fontsize=6)
        axes[row, 0].text(-0.12, 0.5, f"{task}\n{ready.n_feasible}/{len(ready.feasibility)}", transform=axes[row, 0].transAxes,
                          ha="right", va="center", fontsize=8)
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


def samples_beside_real(drawings: dict, tasks: list[str], sources: list[str], rows: list[dict], title: str,
                        out: str | os.PathLike[str], per_source: int = 6) -> Path:
    """One row per task; for each source a block of its first ``per_source`` drawings as the
    recogniser sees them (pen-down rasters), headed by the source and, per row, the task's
    recognised rate. ``drawings``: source -> evaluation/generation_quality.py Drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rate = {(r["source"], r["task"]): r["recognised"] for r in rows}
    sources = [s for s in sources if s in drawings]
    block = per_source + 1  # a narrow first column per block holds the task's rate
    cols = len(sources) * block
    fig, axes = plt.subplots(len(tasks), cols, figsize=(0.62 * cols + 0.9, 0.7 * len(tasks) + 0.5), squeeze=False,
                             gridspec_kw={"width_ratios": ([0.5] + [1] * per_source) * len(sources)})
    for ax in axes.ravel():
        ax.set_axis_off()
    for b, source in enumerate(sources):
        d = drawings[source]
        for k, task in enumerate(tasks):
            mine = d.rasters[d.label == k][:per_source]
            for i, img in enumerate(mine):
                axes[k, b * block + 1 + i].imshow(img, cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
            r = rate.get((source, task))
            if r is not None:
                axes[k, b * block].text(0.9, 0.5, f"{100 * r:.0f}%", transform=axes[k, b * block].transAxes,
                                        ha="right", va="center", fontsize=6, color="tab:blue")
        axes[0, b * block + 1].set_title(f"{source} ({100 * rate.get((source, 'all'), float('nan')):.0f}% recognised)",
                                         fontsize=7, loc="left")
    for k, task in enumerate(tasks):
        axes[k, 0].text(-0.2, 0.5, task, transform=axes[k, 0].transAxes, ha="right", va="center", fontsize=8)
    fig.suptitle(title, fontsize=9)
    return _save(fig, out, dpi=110)
