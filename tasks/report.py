"""Task writing the build report from the per-stage outputs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from prefect import task

import trajectory_lib.reporting.plots as plots_mod
import trajectory_lib.reporting.report as report_mod
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.fileio import write_json_atomic


@task(task_run_name="build-report[{fmt}]",
      cache_policy=stage_cache_policy([report_mod], file_params=("stats_paths", "waypoint_paths")),
      persist_result=True)
def write_build_report(stats_paths: dict[str, str], waypoint_paths: dict[str, str],
                       trajectories: dict[str, list[dict[str, Any]]], failures: dict[str, str],
                       fmt: str, source: str, config_fingerprint: str, data_root: str,
                       dataset: dict[str, Any] | None = None, augment: int = 0) -> dict[str, Any]:
    stats = {cat: json.loads(Path(p).read_text()) for cat, p in stats_paths.items()}
    counts = {}
    for cat, p in waypoint_paths.items():
        with np.load(p) as z:
            counts[cat] = int(len(z["offsets"]) - 1)
    rep = report_mod.build_report(fmt, source, config_fingerprint, stats, failures, counts, trajectories, augment)
    rep["dataset"] = dataset
    path = write_json_atomic(rep, Catalog.load(data_root).path("build_report", format=fmt))
    return with_outputs({"path": str(path)}, path)



@task(task_run_name="figure-trajectories[{fmt}]",
      cache_policy=stage_cache_policy([plots_mod], file_params=("batch_paths",)), persist_result=True)
def plot_trajectories(batch_paths: dict[str, str], fmt: str, data_root: str) -> dict[str, Any]:
    out = plots_mod.plot_trajectory_examples(batch_paths, Catalog.load(data_root).path("figures", name=f"trajectories_{fmt}"))
    return with_outputs({"path": str(out)}, out)
