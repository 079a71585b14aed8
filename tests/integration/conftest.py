"""Shared real fixtures of the integration tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from trajectory_lib.core.config import RunConfig
from trajectory_lib.dataset import shards as sh
from trajectory_lib.pipeline import plan_and_validate
from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings

PER_CLASS = 16
FRACTIONS = {"train": 0.6, "val": 0.2, "test": 0.2}


@pytest.fixture(scope="session")
def tiny_dataset(sample_dir, tmp_path_factory) -> tuple[Path, list[str]]:
    """Real trajectories of the first 16 drawings of two bundled categories, in shards of 8."""
    tmp = tmp_path_factory.mktemp("cvae-data")
    tasks = sorted(p.stem for p in (sample_dir / "simplified").glob("*.ndjson"))[:2]
    cfg = RunConfig()
    batches = []
    for label, cat in enumerate(tasks):
        ingest_file(sample_dir / "simplified" / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.d",
                    quarantine_out=tmp / f"{cat}.q")
        ws = build_waypoint_set(read_drawings(tmp / f"{cat}.d"), label, cfg.canvas, cfg.pen)
        stats = plan_and_validate(save_waypoint_set(ws, tmp / f"{cat}.npz"), 0, PER_CLASS, cfg, tmp / f"{cat}.traj.npz")
        batches.append(stats["path"])
    manifest = tmp / "shards" / "manifest.json"
    config = cfg.trajectory_dict()  # as the build writes it
    sh.write_shards(batches, tmp / "shards", manifest, tasks=tasks, config=config, split_fractions=FRACTIONS,
                    shard_size=8)
    return manifest, tasks


