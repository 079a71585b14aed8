"""Task writing the HDF5 shards and their manifest (the last step of build-dataset)."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task

import trajectory_lib.core.fileio as fileio_mod
import trajectory_lib.core.hashing as hashing_mod
import trajectory_lib.robot.panda as robot_mod
import trajectory_lib.dataset.shards as shards_mod
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.core.catalog import Catalog


@task(task_run_name="shards[{fmt}]",
      cache_policy=stage_cache_policy([shards_mod, robot_mod, hashing_mod, fileio_mod], file_params=("batch_paths",)), persist_result=True)
def write_hdf5_shards(batch_paths: list[str], fmt: str, tasks: list[str], config: dict[str, Any],
                      split_fractions: dict[str, float], shard_size: int, data_root: str) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    out_dir = catalog.path("hdf5_shards", format=fmt, index=0).parent
    manifest_path = catalog.path("shard_manifest", format=fmt)
    logger = get_run_logger()
    manifest = shards_mod.write_shards(
        batch_paths, out_dir, manifest_path, tasks=tasks, config=config, split_fractions=split_fractions,
        shard_size=shard_size, progress=lambda k, n: logger.info("shard %d/%d written", k, n))
    logger.info("dataset %s: %d trajectories in %d shards, %.0f bytes per trajectory", manifest["dataset_version"],
                manifest["n_trajectories"], manifest["n_shards"], manifest["bytes_per_trajectory"])
    return with_outputs({"manifest": str(manifest_path), "dataset_version": manifest["dataset_version"],
                         "n_trajectories": manifest["n_trajectories"], "n_shards": manifest["n_shards"]},
                        manifest_path, *(out_dir / e["file"] for e in manifest["shards"]))
