"""Task planning and validating one batch of drawings (seconds of work each)."""

from __future__ import annotations

import os
from typing import Any

from prefect import get_run_logger, task

import trajectory_lib.canvas as canvas_mod
import trajectory_lib.pipeline as pipeline_mod
import trajectory_lib.planning as planning_mod
import trajectory_lib.resample as resample_mod
import trajectory_lib.robot as robot_mod
import trajectory_lib.scene as scene_mod
import trajectory_lib.simulation as simulation_mod
import trajectory_lib.trajectory as trajectory_mod
import trajectory_lib.trajectory_io as trajectory_io_mod
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.catalog import Catalog
from trajectory_lib.config import RunConfig

# The run-configuration sections that change a trajectory; the others stay out of the key.
TRAJECTORY_SECTIONS = ("canvas", "pen", "scene", "planning", "validation")
_MODULES = [canvas_mod, pipeline_mod, planning_mod, resample_mod, robot_mod, scene_mod, simulation_mod,
            trajectory_mod, trajectory_io_mod]


@task(task_run_name="plan[{fmt}/{category}#{batch}]",
      cache_policy=stage_cache_policy(_MODULES, file_params=("waypoints_path",)), persist_result=True)
def plan_validate_batch(waypoints_path: str, fmt: str, category: str, batch: int, start: int, stop: int,
                        trajectory_config: dict[str, Any], data_root: str) -> dict[str, Any]:
    cfg = RunConfig.from_dict({k: trajectory_config[k] for k in TRAJECTORY_SECTIONS})
    out = Catalog.load(data_root).path("trajectories", format=fmt, category=category, batch=batch)
    result = pipeline_mod.plan_and_validate(waypoints_path, start, stop, cfg, out)
    get_run_logger().info("%s #%d: %d/%d valid, rejections %s, %d/%d transits by OMPL, %.1f s", category, batch,
                          result["valid"], result["drawings"], result["rejection_reasons"] or "none",
                          result["transits_ompl"], result["transits"], sum(result["timing"].values()))
    return with_outputs({**result, "category": category, "batch": batch, "worker_pid": os.getpid()}, out)
