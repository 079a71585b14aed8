"""Evaluation figures (PNG): generated vs commanded paths and joints, latent interpolation, bars."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _canvas_xy(tip: np.ndarray, world_T_canvas: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> canvas frame (..., 3): x away from the robot, z above the surface."""
    R, t = world_T_canvas[:3, :3], world_T_canvas[:3, 3]
    return (tip - t) @ R


def _strip(ax, panels: list[np.ndarray], titles: list[str], lim, vmax: float, gap: float = 0.02):
    """Panels of canvas-frame points side by side on one axes (one axes per row: a figure of 30
    small drawings costs the time of a few axes, not of 30)."""
    (x0, x1), (y0, y1) = lim
    width = x1 - x0 + gap
    sc = None
    for i, (p, title) in enumerate(zip(panels, titles)):
        dx = i * width - x0
        sc = ax.scatter(-p[:, 1] + dx, p[:, 0], c=p[:, 2], s=1.5, marker=".", linewidths=0, cmap="viridis",
                        vmin=0.0, vmax=vmax)
        ax.add_patch(_rect(x0 + dx, y0, x1 - x0, y1 - y0))
        ax.text(x0 + dx + (x1 - x0) / 2, y1 + 0.004, title, ha="center", va="bottom", fontsize=7)
    ax.set_xlim(-gap / 2, len(panels) * width - gap / 2)
    ax.set_ylim(y0 - 0.005, y1 + 0.03)
    ax.set_aspect("equal")
    ax.set_axis_off()
    return sc


def _rect(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, lw=0.6, color="0.5")


def paths_on_canvas(data: dict[str, np.ndarray], tasks: list[str], world_T_canvas: np.ndarray, title: str,
                    out: str | os.PathLike[str]) -> Path:
    """Per task: the command path (top row) and the generated paths (bottom row), height above
    the canvas as colour (the paper's Fig. 5 style), seen from above with canvas +x up."""
    plt = _plt()
    labels = data["label"]
    cmd = _canvas_xy(data["command_tip"], world_T_canvas)
    gen = _canvas_xy(data["path_tip"], world_T_canvas)
    vmax = float(max(np.nanmax(cmd[..., 2]), np.nanmax(gen[..., 2])))
    lim = _limits(np.concatenate([cmd.reshape(-1, 3), gen.reshape(-1, 3)]))
    fig, axes = plt.subplots(2, 1, figsize=(2.2 * len(labels), 5.6), squeeze=False)
    _strip(axes[0, 0], [cmd[c] for c in range(len(labels))], [f"{tasks[k]}: command" for k in labels], lim, vmax)
    # every other step of the generated paths: the same picture at this size, half the drawing time
    sc = _strip(axes[1, 0], [gen[c][:, ::2].reshape(-1, 3) for c in range(len(labels))],
                [f"{tasks[k]}: {gen.shape[1]} generated" for k in labels], lim, vmax)
    fig.suptitle(title, fontsize=9)
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.6, label="tip height above canvas (m)")
    return _save(fig, out)


def joints_vs_command(data: dict[str, np.ndarray], tasks: list[str], title: str, out: str | os.PathLike[str],
                      which: int = 0) -> Path:
    """The 7 joint angles of one command (black) and its generated paths (colour) over the steps."""
    plt = _plt()
    fig, axes = plt.subplots(7, 1, figsize=(7, 9), sharex=True)
    fig.subplots_adjust(left=0.11, right=0.98, bottom=0.05, top=0.95, hspace=0.12)  # fixed: no second draw to fit
    q_cmd, q_gen = data["command_joints"][which], data["path_joints"][which]
    for j, ax in enumerate(axes):
        ax.plot(q_gen[:, :, j].T, lw=0.6, alpha=0.6)
        ax.plot(q_cmd[:, j], "k", lw=1.2)
        ax.set_ylabel(f"q{j + 1} (rad)", fontsize=7)
    axes[-1].set_xlabel("step")
    fig.suptitle(f"{title}: {tasks[data['label'][which]]}, command (black) vs {len(q_gen)} generated", fontsize=9,
                 y=0.985)
    return _save(fig, out, tight_bbox=False)


def interpolation_strip(interp: dict[str, np.ndarray], tasks: list[str], world_T_canvas: np.ndarray, title: str,
                        out: str | os.PathLike[str], max_rows: int = 4) -> Path:
    """z = z_i + alpha (z_j - z_i): one row per task, one drawing per alpha; the tip path with
    its height as colour, on common axes (a row that does not change: the decoder ignores z there)."""
    plt = _plt()
    tips, labels, alphas = interp["tip"][:max_rows], interp["label"][:max_rows], interp["alpha"]
    pts = _canvas_xy(tips, world_T_canvas)
    lim = _limits(pts)
    vmax = float(pts[..., 2].max())
    fig, axes = plt.subplots(len(labels), 1, figsize=(1.5 * len(alphas), 1.9 * len(labels)), squeeze=False)
    for r, label in enumerate(labels):
        _strip(axes[r, 0], [pts[r, c] for c in range(len(alphas))],
               [f"{tasks[label]} α={a:.2f}" for a in alphas], lim, vmax)
    fig.suptitle(title, fontsize=9)
    return _save(fig, out)


def accuracy_bars(table2: pd.DataFrame, out: str | os.PathLike[str], split: str = "test") -> Path:
    """Path accuracy and repeatability (mean ± std, cm) per task and latent size, one row per recipe."""
    plt = _plt()
    t = table2[(table2.split == split) & (table2.condition == "clean")]
    recipes = sorted(set(t.recipe), key=lambda s: (s != "paper", s))
    # one colour per latent size across the figure (its one legend); latent 0 is the task-mean's
    colours = {k: f"C{i}" for i, k in enumerate(sorted(t.latent.unique()))}
    label = {k: f"Model {k}" if k else "task mean (no code)" for k in colours}
    fig, axes = plt.subplots(len(recipes), 2, figsize=(12, 3.2 * len(recipes)), squeeze=False)
    for r, recipe in enumerate(recipes):
        tl = t[t.recipe == recipe]
        tasks = tl.sort_values("label").task.unique()
        latents = sorted(tl.latent.unique())
        width = 0.8 / max(len(latents), 1)
        for c, metric in enumerate(("path_accuracy_cm", "path_repeatability_cm")):
            ax = axes[r, c]
            for i, k in enumerate(latents):
                rows = tl[tl.latent == k].set_index("task").reindex(tasks)
                ax.bar(np.arange(len(tasks)) + i * width, rows[f"{metric}_mean"], width,
                       yerr=rows[f"{metric}_std"], capsize=2, color=colours[k], label=label[k])
            ax.set_xticks(np.arange(len(tasks)) + width * (len(latents) - 1) / 2, tasks, rotation=30, fontsize=8)
            ax.set_ylabel(f"{metric.replace('_cm', '').replace('_', ' ')} (cm)")
            ax.set_title(f"{recipe} recipe, {split} command paths", fontsize=9)
    # one legend for the figure (placing one per axes at its "best" spot was a third of the drawing)
    handles: dict[str, Any] = {}
    for ax in axes.ravel():
        for h, name in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(name, h)
    names = [label[k] for k in colours if label[k] in handles]
    fig.legend([handles[n] for n in names], names, loc="upper center", ncol=max(len(names), 1), fontsize=8,
               bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))  # once: no constrained layout, no tight bbox
    return _save(fig, out, tight_bbox=False)


def noise_sweep(sweep: pd.DataFrame, out: str | os.PathLike[str]) -> Path:
    """Path accuracy against the input noise's level, one panel per kind, one line per family
    (metrics/tables.py noise_sweep); the clean input is drawn at the left edge."""
    plt = _plt()
    kinds = sorted(sweep.noise.unique())
    fig, axes = plt.subplots(1, len(kinds), figsize=(5.5 * len(kinds), 4), squeeze=False)
    levels = sweep.level[sweep.level > 0]
    clean_x = float(levels.min()) / 10 if len(levels) else 1e-5
    for ax, kind in zip(axes[0], kinds):
        for model, g in sweep[sweep.noise == kind].groupby("model", sort=True):
            g = g.sort_values("level")
            x = np.where(g.level > 0, g.level, clean_x)
            ax.plot(x, g.path_accuracy_cm_mean, marker="o", label=model)
        ax.set_xscale("log")
        ticks = [clean_x] + sorted(levels.unique())
        ax.set_xticks(ticks, ["clean"] + [f"{v:g}" for v in ticks[1:]], fontsize=8)
        ax.minorticks_off()
        ax.set_xlabel("variance" if kind == "gaussian" else "peak")
        ax.set_ylabel("path accuracy AP (cm)")
        ax.set_title(f"{kind} noise on the command")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, out)


def _limits(pts: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """Common (horizontal, vertical) plot limits of canvas-frame points, seen from above."""
    p = pts.reshape(-1, 3)
    pad = 0.01
    return ((float(-p[:, 1].max()) - pad, float(-p[:, 1].min()) + pad), (float(p[:, 0].min()) - pad, float(p[:, 0].max()) + pad))


def _frame(ax, lim) -> None:
    ax.set_xlim(*lim[0])
    ax.set_ylim(*lim[1])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _save(fig, out: str | os.PathLike[str], tight_bbox: bool = True) -> Path:
    """``fig`` written to ``out`` atomically (a temporary file, then renamed). A tight bounding box
    costs a second draw of the figure; one laid out already (``tight_layout``) needs none."""
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight" if tight_bbox else None)
    plt.close(fig)
    os.replace(tmp, out)
    return out
