"""Task planning and validating one batch of drawings (seconds of work each)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task

import trajectory_lib.core.config as config_mod
import trajectory_lib.core.fileio as fileio_mod
import trajectory_lib.dataset.trajectory_io as trajectory_io_mod
import trajectory_lib.pipeline as pipeline_mod
import trajectory_lib.sketches.canvas as canvas_mod
from tasks.caching import stage_cache_policy, with_outputs
from tasks.compute_pool import map_in_pool
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import TRAJECTORY_SECTIONS, RunConfig  # the sections in the key

# every library module a batch's result depends on: a change to any re-plans the batches. The
# robot, planning and simulation packages by their files, every one (the compiled kernels among
# them, which the flow process does not import).
_PACKAGES = [Path(pipeline_mod.__file__).parent / name for name in ("robot", "planning", "simulation")]
_MODULES = [config_mod, fileio_mod, trajectory_io_mod, pipeline_mod, canvas_mod,
            *sorted(p for d in _PACKAGES for p in d.glob("*.py"))]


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
      cache_policy=stage_cache_policy(_MODULES, exclude=("processes", "piece_size")), persist_result=True)
def plan_validate_batch(waypoints_path: str, waypoints_sha256: str, fmt: str, category: str, batch: int, start: int,
                        stop: int, trajectory_config: dict[str, Any], data_root: str, processes: int = 0,
                        piece_size: int = 32) -> dict[str, Any]:
    """``waypoints_sha256``: the waypoint file's digest, from the ingest task's result (checked
    there on a cache hit), so the key names the content without hashing the whole category file
    again for every batch. ``processes`` > 0: compute in the shared local pool of that many
    processes (the task itself runs in a thread of the flow), in pieces of ``piece_size``
    drawings; 0: compute here (a Dask worker). Neither is part of the cache key: a drawing's
    trajectory does not depend on which others it is planned with."""
    cfg = trajectory_run_config(trajectory_config)
    out = Catalog.load(data_root).path("trajectories", format=fmt, category=category, batch=batch)
    if processes > 0:  # in pieces (the build's last batches) the batch spreads over the pool
        pieces = map_in_pool(processes, pipeline_mod.plan_piece,
                             [(waypoints_path, a, b, cfg) for a, b in pipeline_mod.piece_bounds(start, stop, piece_size)],
                             warm_config_json=json.dumps(trajectory_config, sort_keys=True))
        result = pipeline_mod.save_pieces(pieces, waypoints_path, cfg, out, waypoints_sha256)
    else:
        result = pipeline_mod.plan_and_validate(waypoints_path, start, stop, cfg, out, waypoints_sha256)
    get_run_logger().info("%s #%d: %d/%d valid, rejections %s, %d/%d transits by OMPL, %.1f s", category, batch,
                          result["valid"], result["drawings"], result["rejection_reasons"] or "none",
                          result["transits_ompl"], result["transits"], sum(result["timing"].values()))
    return with_outputs({**result, "category": category, "batch": batch}, out)
