"""The generated drawings on the canvas: feasible in one colour, rejected in another with the reason."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from trajectory_lib.generation.generate import RobotReady


def generated_on_canvas(ready: RobotReady, world_T_canvas: np.ndarray, title: str, out: str | os.PathLike[str],
                        columns: int = 8) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(ready.feasibility)
    rows = max(1, -(-n // columns))
    fig, axes = plt.subplots(rows, min(columns, max(n, 1)), figsize=(1.9 * min(columns, max(n, 1)), 2.1 * rows),
                             squeeze=False)
    R, t = world_T_canvas[:3, :3], world_T_canvas[:3, 3]
    for ax in axes.ravel():
        ax.set_axis_off()
    for i, f in enumerate(ready.feasibility):
        ok_i = ready.timed[i] is not None
        ax = axes.ravel()[i]
        tips = f.tips if np.isfinite(f.tips).all() else np.zeros((0, 3))
        p = (tips - t) @ R
        colour = "tab:green" if ok_i else "tab:red"
        down = np.where(f.pen_down[:, None], p, np.nan) if len(p) else p
        up = np.where(~f.pen_down[:, None], p, np.nan) if len(p) else p
        ax.plot(-up[:, 1], up[:, 0], ":", color="0.6", lw=0.6)
        ax.plot(-down[:, 1], down[:, 0], "-", color=colour, lw=1.0)
        ax.set_aspect("equal")
        ax.set_axis_on()
        ax.set_xticks([])
        ax.set_yticks([])
        for side in ax.spines.values():
            side.set_color(colour)
        reason = f"{f.reason} @ {f.step}" if not f.valid else "timing_failed"
        ax.set_title("feasible" if ok_i else reason, fontsize=7, color=colour)
    ok = ready.n_feasible
    fig.suptitle(f"{title}: {ok}/{n} feasible (green; rejected in red with reason and step)", fontsize=9)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
