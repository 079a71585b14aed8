"""A category file -> validated, de-duplicated, capped records -> canvas waypoints: the work of
the build's ingest task, in the library (the task only adds the catalog's paths and logging).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from trajectory_lib.core.config import CanvasConfig, PenConfig
from trajectory_lib.core.fileio import write_json_atomic
from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings


def ingest_to_waypoints(raw_path: str | Path, fmt: str, category: str, paths: dict[str, str | Path], label: int,
                        canvas: CanvasConfig, pen: PenConfig, per_class: int | None = None,
                        max_line_bytes: int = 1_000_000, rdp_epsilon: float = 2.0,
                        progress: Callable[[int], None] | None = None, augment: int = 0,
                        augment_rotation_deg: float = 10.0, augment_scale: tuple[float, float] = (0.75, 1.0),
                        augment_stretch: float = 0.0) -> dict[str, Any]:
    """Parse, validate, quarantine, de-duplicate and cap one category file, then scale its
    drawings to canvas waypoints. ``paths``: where the drawings, quarantine, ingest stats and
    waypoints go (the catalog's); ``augment`` copies per drawing (canvas.py). Returns the ingest
    stats, the waypoint count and the number of drawings in the waypoint set."""
    paths = {k: Path(v) for k, v in paths.items()}
    stats = ingest_file(raw_path, fmt, category, drawings_out=paths["drawings"], quarantine_out=paths["quarantine"],
                        per_class=per_class, max_line_bytes=max_line_bytes, rdp_epsilon=rdp_epsilon,
                        progress=progress)
    write_json_atomic(stats.to_dict(), paths["ingest_stats"])
    ws = build_waypoint_set(read_drawings(paths["drawings"]), label, canvas, pen, augment, augment_rotation_deg,
                            tuple(augment_scale), augment_stretch)
    save_waypoint_set(ws, paths["waypoints"])
    return {**stats.to_dict(), "waypoints": len(ws.points), "drawings": len(ws), "augmented": len(ws) - stats.accepted}
