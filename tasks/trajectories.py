"""Task planning and validating one batch of drawings (seconds of work each)."""

from __future__ import annotations

import json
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
from tasks.compute_pool import run_in_pool
from trajectory_lib.catalog import Catalog
from trajectory_lib.config import RunConfig

# The run-configuration sections that change a trajectory; the others stay out of the key.
TRAJECTORY_SECTIONS = ("canvas", "pen", "scene", "planning", "validation")
_MODULES = [canvas_mod, pipeline_mod, planning_mod, resample_mod, robot_mod, scene_mod, simulation_mod,
            trajectory_mod, trajectory_io_mod]


def trajectory_run_config(trajectory_config: dict[str, Any]) -> RunConfig:
    return RunConfig.from_dict({k: trajectory_config[k] for k in TRAJECTORY_SECTIONS})


def _retry_broken_pool(task: Any, task_run: Any, state: Any) -> bool:
    """Retry only when a worker process died under the batch (the pool is remade)."""
    from concurrent.futures.process import BrokenProcessPool

    try:
        state.result()
    except BrokenProcessPool:
        return True
    except Exception:
        return False
    return False


@task(task_run_name="plan[{fmt}/{category}#{batch}]", retries=1, retry_condition_fn=_retry_broken_pool,
      cache_policy=stage_cache_policy(_MODULES, file_params=("waypoints_path",), exclude=("processes",)),
      persist_result=True)
def plan_validate_batch(waypoints_path: str, fmt: str, category: str, batch: int, start: int, stop: int,
                        trajectory_config: dict[str, Any], data_root: str, processes: int = 0) -> dict[str, Any]:
    """``processes`` > 0: compute in the shared local pool of that many processes (the task itself
    runs in a thread of the flow); 0: compute here (a Dask worker). Not part of the cache key."""
    cfg = trajectory_run_config(trajectory_config)
    out = Catalog.load(data_root).path("trajectories", format=fmt, category=category, batch=batch)
    if processes > 0:
        result = run_in_pool(processes, pipeline_mod.plan_and_validate, waypoints_path, start, stop, cfg, str(out),
                             warm_config_json=json.dumps(trajectory_config, sort_keys=True))
    else:
        result = pipeline_mod.plan_and_validate(waypoints_path, start, stop, cfg, out)
    get_run_logger().info("%s #%d: %d/%d valid, rejections %s, %d/%d transits by OMPL, %.1f s", category, batch,
                          result["valid"], result["drawings"], result["rejection_reasons"] or "none",
                          result["transits_ompl"], result["transits"], sum(result["timing"].values()))
    return with_outputs({**result, "category": category, "batch": batch}, out)
