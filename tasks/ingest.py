"""Tasks for the ingestion stages: download; parse + quarantine + scale to canvas waypoints."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task

import trajectory_lib.sketches.canvas as canvas_mod
import trajectory_lib.core.config as config_mod
import trajectory_lib.core.hashing as hashing_mod
import trajectory_lib.sketches.quickdraw as quickdraw
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import CanvasConfig, PenConfig
from trajectory_lib.core.fileio import write_json_atomic


def _source_fingerprint(params: dict[str, Any]) -> str:
    source, fmt, category = params["source"], params["fmt"], params["category"]
    if quickdraw.is_remote(source):
        return quickdraw.remote_fingerprint(quickdraw.category_url(source, fmt, category))
    try:
        return quickdraw.sha256_file(quickdraw.local_source_file(source, fmt, category))
    except quickdraw.SourceNotFoundError:
        return "missing"


def _retry_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Retry network trouble, not a category that does not exist or a bad name."""
    try:
        state.result()
    except (quickdraw.SourceNotFoundError, quickdraw.InvalidCategoryError):
        return False
    except Exception:
        return True
    return False


@task(task_run_name="download[{fmt}/{category}]", retries=2, retry_delay_seconds=2,
      retry_condition_fn=_retry_transient,
      cache_policy=stage_cache_policy([quickdraw], extra=_source_fingerprint), persist_result=True)
def download_raw(source: str, fmt: str, category: str, data_root: str) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    dest = catalog.path("raw_ndjson", format=fmt, category=category)
    result = quickdraw.download_category(source, fmt, category, dest)
    get_run_logger().info("downloaded %s (%d bytes, %d attempt(s)%s)", result.url, result.bytes,
                          result.attempts, ", resumed" if result.resumed else "")
    return with_outputs({"path": str(result.path)}, result.path)


@task(task_run_name="ingest[{fmt}/{category}]",
      cache_policy=stage_cache_policy([quickdraw, hashing_mod, canvas_mod, config_mod], file_params=("raw_path",)),
      persist_result=True)
def ingest_category(raw_path: str, fmt: str, category: str, ingest: dict[str, Any], label: int,
                    canvas: dict[str, Any], pen: dict[str, Any], data_root: str) -> dict[str, Any]:
    """Parse, validate, quarantine, de-duplicate and cap one category file, then scale its
    drawings to canvas waypoints. One task, not two: each step takes a fraction of a second, and
    every task run costs ~70 ms of CPU (client and server) on the cores that plan."""
    catalog = Catalog.load(data_root)
    paths = {name: catalog.path(name, format=fmt, category=category)
             for name in ("drawings", "quarantine", "ingest_stats", "waypoints")}
    logger = get_run_logger()
    stats = quickdraw.ingest_file(
        raw_path, fmt, category, drawings_out=paths["drawings"], quarantine_out=paths["quarantine"],
        per_class=ingest.get("per_class"), max_line_bytes=ingest.get("max_line_bytes", 1_000_000),
        rdp_epsilon=ingest.get("rdp_epsilon", 2.0),
        progress=lambda n: logger.info("%s: %d lines read", category, n))
    write_json_atomic(stats.to_dict(), paths["ingest_stats"])
    ws = canvas_mod.build_waypoint_set(quickdraw.read_drawings(paths["drawings"]), label,
                                       CanvasConfig(**{**canvas, "center_xyz": tuple(canvas["center_xyz"])}),
                                       PenConfig(**pen))
    paths["waypoints"] = canvas_mod.save_waypoint_set(ws, paths["waypoints"])
    logger.info("%s: %d accepted, %d quarantined, %d duplicates, %d capped; %d waypoints", category,
                stats.accepted, stats.quarantined, stats.duplicates, stats.capped, len(ws.points))
    return with_outputs({k: str(v) for k, v in paths.items()}, *paths.values())
