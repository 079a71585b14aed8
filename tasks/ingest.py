"""Tasks for the ingestion stages: download; parse + quarantine + scale to canvas waypoints."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task

import trajectory_lib.sketches.canvas as canvas_mod
import trajectory_lib.core.config as config_mod
import trajectory_lib.core.hashing as hashing_mod
import trajectory_lib.sketches.ingest as ingest_mod
import trajectory_lib.sketches.quickdraw as quickdraw
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import CanvasConfig, PenConfig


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


def _local_source_fingerprint(params: dict[str, Any]) -> str:
    """A local source's file content (the ingest copies it itself); nothing for a downloaded file,
    whose content the key already holds through ``raw_path``."""
    return "" if params.get("source") is None else _source_fingerprint(params)


@task(task_run_name="ingest[{fmt}/{category}]",
      cache_policy=stage_cache_policy([quickdraw, hashing_mod, canvas_mod, config_mod, ingest_mod],
                                      file_params=("raw_path",), extra=_local_source_fingerprint),
      persist_result=True)
def ingest_category(raw_path: str | None, fmt: str, category: str, ingest: dict[str, Any], label: int,
                    canvas: dict[str, Any], pen: dict[str, Any], data_root: str,
                    source: str | None = None) -> dict[str, Any]:
    """Parse, validate, quarantine, de-duplicate and cap one category file, then scale its
    drawings to canvas waypoints (trajectory_lib.sketches.ingest.ingest_to_waypoints). One task, not
    two: each step takes a fraction of a second, and every task run costs CPU (client and
    server) on the cores that plan. It computes here, in a thread of the flow, while the pool's
    processes get ready (in the pool it would wait for them: ~1 s later at the start).

    ``raw_path``: the file :func:`download_raw` fetched; or None with a local ``source``, whose
    file this task copies into the raw folder itself (a download task per category costs a task
    run, and it was first on the build's critical path)."""
    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    paths = {name: str(catalog.path(name, format=fmt, category=category))
             for name in ("drawings", "quarantine", "ingest_stats", "waypoints")}
    if raw_path is None:
        if source is None:
            raise ValueError("ingest needs a downloaded raw_path or a local source")
        copied = quickdraw.download_category(source, fmt, category, catalog.path("raw_ndjson", format=fmt, category=category))
        raw_path = str(copied.path)
        logger.info("copied %s (%d bytes)", copied.url, copied.bytes)
        paths["raw"] = raw_path
    stats = ingest_mod.ingest_to_waypoints(
        raw_path, fmt, category, paths, label, CanvasConfig(**{**canvas, "center_xyz": tuple(canvas["center_xyz"])}),
        PenConfig(**pen), ingest.get("per_class"), ingest.get("max_line_bytes", 1_000_000),
        ingest.get("rdp_epsilon", 2.0), progress=lambda n: logger.info("%s: %d lines read", category, n),
        augment=ingest.get("augment", 0), augment_rotation_deg=ingest.get("augment_rotation_deg", 10.0),
        augment_scale=tuple(ingest.get("augment_scale", (0.75, 1.0))),
        augment_stretch=ingest.get("augment_stretch", 0.0))
    logger.info("%s: %d lines, %d accepted, %d quarantined, %d duplicates, %d capped; %d waypoints of %d drawings "
                "(%d augmented copies)", category, stats["lines"], stats["accepted"], stats["quarantined"],
                stats["duplicates"], stats["capped"], stats["waypoints"], stats["drawings"], stats["augmented"])
    return with_outputs(paths, *paths.values())
