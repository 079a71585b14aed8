"""Figures for people: what the robot draws, and how its joints move."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from trajectory_lib.dataset.trajectory_io import load_batch


def plot_trajectory_examples(batch_paths: dict[str, str], out: str | os.PathLike[str], per_category: int = 1,
                             max_columns: int = 8) -> Path:
    """One column per category (the first ``max_columns``): the pen-tip path seen from above
    (pen down solid, pen up dotted) and the 7 joint angles over the 512 steps (pen down shaded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = []
    for cat, path in sorted(batch_paths.items())[:max_columns]:
        b = load_batch(path)
        for n in range(min(per_category, len(b))):
            items.append((cat, b.key_id[n], b.tip_xyz[n], b.pen[n].astype(bool), b.joints[n]))
    items = items[:max_columns]
    cols = max(1, len(items))
    fig, axes = plt.subplots(2, cols, figsize=(2.6 * cols, 5.2), squeeze=False)
    for c, (cat, key, tip, pen, joints) in enumerate(items):
        ax = axes[0, c]
        # world x (away from the robot) up, world y to the left: the drawing as seen from behind the robot
        # a segment is pen-down when both of its ends are; NaN breaks the line elsewhere
        seg_down = np.concatenate([pen[:-1] & pen[1:], [False]])
        down = np.where((seg_down | np.concatenate([[False], seg_down[:-1]]))[:, None], tip, np.nan)
        up = np.where((~seg_down | np.concatenate([[True], ~seg_down[:-1]]))[:, None], tip, np.nan)
        ax.plot(-up[:, 1], up[:, 0], ":", color="tab:blue", lw=1)
        ax.plot(-down[:, 1], down[:, 0], "-", color="k", lw=1)
        ax.set_aspect("equal")
        ax.set_title(f"{cat}\n{key}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        ax = axes[1, c]
        ax.plot(joints, lw=0.8)
        ax.fill_between(np.arange(len(pen)), joints.min(), joints.max(), where=pen, color="0.9", step="mid")
        ax.set_xlabel("step", fontsize=7)
        ax.tick_params(labelsize=6)
    axes[1, 0].set_ylabel("joint angle (rad)", fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return out
