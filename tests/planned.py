"""Real planned trajectories for the integration tests' fixtures (a helper, not a test)."""

from __future__ import annotations

from pathlib import Path

from trajectory_lib.core.config import RunConfig
from trajectory_lib.pipeline import plan_and_validate
from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings


def planned_batches(sample_dir: Path, tmp: Path, tasks: list[str], per_class: int, cfg: RunConfig) -> list[Path]:
    """Real trajectories of the first ``per_class`` drawings of each bundled category (label =
    index in ``tasks``): one planned and validated batch file per category."""
    batches = []
    for label, cat in enumerate(tasks):
        ingest_file(sample_dir / "simplified" / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.d",
                    quarantine_out=tmp / f"{cat}.q")
        ws = build_waypoint_set(read_drawings(tmp / f"{cat}.d"), label, cfg.canvas, cfg.pen)
        batches.append(plan_and_validate(save_waypoint_set(ws, tmp / f"{cat}.npz"), 0, per_class, cfg,
                                         tmp / f"{cat}.traj.npz")["path"])
    return batches
