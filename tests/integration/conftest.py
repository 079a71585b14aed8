"""Shared real fixtures of the integration tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.planned import planned_batches
from trajectory_lib.core.config import RunConfig
from trajectory_lib.dataset import shards as sh

PER_CLASS = 16
FRACTIONS = {"train": 0.6, "val": 0.2, "test": 0.2}


@pytest.fixture(scope="session")
def tiny_dataset(sample_dir, tmp_path_factory) -> tuple[Path, list[str]]:
    """Real trajectories of the first 16 drawings of two bundled categories, in shards of 8."""
    tmp = tmp_path_factory.mktemp("cvae-data")
    tasks = sorted(p.stem for p in (sample_dir / "simplified").glob("*.ndjson"))[:2]
    cfg = RunConfig()
    batches = planned_batches(sample_dir, tmp, tasks, PER_CLASS, cfg)
    manifest = tmp / "shards" / "manifest.json"
    config = cfg.trajectory_dict()  # as the build writes it
    sh.write_shards(batches, tmp / "shards", manifest, tasks=tasks, config=config, split_fractions=FRACTIONS,
                    shard_size=8)
    return manifest, tasks


