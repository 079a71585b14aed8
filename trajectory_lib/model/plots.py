"""Training figures: the loss curve of a run (PNG, matplotlib's Agg canvas, no pyplot state)."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def loss_curve(history: Sequence[Any], out: str | os.PathLike[str], title: str = "") -> Path:
    """Train and validation total loss per epoch (best epoch marked) and, beside it, the
    validation pen-tip distance in mm. ``history``: EpochMetrics (training.py)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    epochs = [h.epoch for h in history]
    fig = Figure(figsize=(9, 3.4))
    FigureCanvasAgg(fig)
    ax, ax_tip = fig.subplots(1, 2)
    ax.plot(epochs, [h.train["total"] for h in history], label="train")
    ax.plot(epochs, [h.val["total"] for h in history], label="validation")
    if history:
        best = history[-1].best_epoch
        ax.axvline(best, color="grey", ls=":", lw=1, label=f"best (epoch {best})")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (recon + KL [+ task space])")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    tips = [1000 * h.val["task_space"] for h in history]
    if any(not math.isnan(t) for t in tips):
        ax_tip.plot(epochs, tips, color="tab:green")
    ax_tip.set_xlabel("epoch")
    ax_tip.set_ylabel("validation pen-tip distance (mm)")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    return out
