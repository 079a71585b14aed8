"""Flow ``build-dataset``: Quick, Draw! files -> validated records -> canvas waypoints -> report.

Steps, per category (categories run concurrently):
1. download the category file (network retries live only here);
2. parse, validate and quarantine; de-duplicate; apply the per-class cap;
3. scale the strokes to canvas waypoints in the world frame;
4. plan and validate trajectories in batches (nested flow ``plan-trajectories``, on a process
   pool of ``run.execution.workers`` or on the Dask cluster at ``run.execution.dask_address``);
then 5. write the HDF5 shards and manifest, 6. the build report and 7. a figure of examples.
Every task is cached across runs (content of its input files + library code + parameters),
with results persisted under the data root, so a rerun after a failure resumes.
A category whose file is bad fails alone; the report names it and the flow ends Failed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.futures import wait
from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner

from tasks.ingest import download_raw, ingest_category, scale_waypoints
from tasks.report import plot_trajectories, write_build_report
from tasks.shards import write_hdf5_shards
from tasks.trajectories import TRAJECTORY_SECTIONS, plan_validate_batch
from trajectory_lib.config import ExecutionSection
from trajectory_lib.catalog import Catalog
from trajectory_lib.config import RunConfig
from trajectory_lib.quickdraw import check_category, sample_source


class BuildFailed(RuntimeError):
    """Some categories failed; the report was still written."""


def resolve_config(catalog: Catalog, fmt: str | None = None, categories: list[str] | None = None,
                   per_class: int | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> RunConfig:
    cfg = RunConfig.from_dict(catalog.run_defaults)
    cfg = cfg.with_overrides(ingest={"format": fmt, "categories": tuple(categories) if categories else None,
                                     "per_class": per_class})
    return cfg.with_overrides(**(overrides or {}))


def planning_runner(execution: ExecutionSection) -> TaskRunner:
    """Where the batch tasks run: an existing Dask cluster, else a local process pool."""
    if execution.dask_address:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(address=execution.dask_address)
    if execution.workers > 1:
        return ProcessPoolTaskRunner(max_workers=execution.workers)
    return ThreadPoolTaskRunner(max_workers=1)


@flow(name="plan-trajectories")
def plan_trajectories(jobs: list[dict[str, Any]], result_storage: str) -> list[dict[str, Any]]:
    """Run the batch tasks; returns one dict per job: the task's result or its error."""
    task = plan_validate_batch.with_options(result_storage=Path(result_storage))
    futures = [task.submit(**job) for job in jobs]
    wait(futures)
    out = []
    for job, fut in zip(jobs, futures):
        if fut.state.is_completed():
            out.append({**fut.result(), "state": fut.state.name})
        else:
            out.append({"category": job["category"], "batch": job["batch"], "state": fut.state.name,
                        "error": _error_message(fut)})
    return out


@flow(name="build-dataset", task_runner=ThreadPoolTaskRunner(max_workers=2), log_prints=False)
def build_dataset(source: str | None = None, format: str | None = None, categories: list[str] | None = None,
                  per_class: int | None = None, data_root: str | None = None,
                  overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Build the dataset; returns the report path and each task run's final state name.

    ``overrides`` replaces single run-configuration fields, e.g.
    ``{"execution": {"workers": 1}, "planning": {"force_ompl": True}}``.
    """
    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    cfg = resolve_config(catalog, format, categories, per_class, overrides)
    fmt = cfg.ingest.format
    cats = [check_category(c) for c in cfg.ingest.categories]
    src = source or str(sample_source())
    root = str(catalog.data_root)
    storage = dict(result_storage=Path(catalog.path("task_results")))
    ingest_cfg = {"per_class": cfg.ingest.per_class, "max_line_bytes": cfg.ingest.max_line_bytes,
                  "rdp_epsilon": cfg.ingest.rdp_epsilon}
    canvas, pen = cfg.to_dict()["canvas"], cfg.to_dict()["pen"]
    logger.info("build-dataset: %d categories (%s) from %s into %s", len(cats), fmt, src, root)

    # 1-3: per category, chained through futures.
    downloads = {c: download_raw.with_options(**storage).submit(src, fmt, c, root) for c in cats}
    ingests = {c: ingest_category.with_options(**storage).submit(downloads[c], fmt, c, ingest_cfg, root)
               for c in cats}
    wait(list(ingests.values()))
    failures: dict[str, str] = {}
    stats_paths, drawings = {}, {}
    for c in cats:
        for fut in (downloads[c], ingests[c]):
            if fut.state.is_failed() or fut.state.is_crashed():
                failures.setdefault(c, _error_message(fut))
        if c not in failures:
            out = ingests[c].result()
            stats_paths[c], drawings[c] = out["ingest_stats"], out["drawings"]
    scales = {c: scale_waypoints.with_options(**storage).submit(drawings[c], fmt, c, cats.index(c), canvas, pen, root)
              for c in drawings}
    wait(list(scales.values()))
    waypoint_paths = {}
    for c, fut in scales.items():
        if fut.state.is_completed():
            waypoint_paths[c] = fut.result()
        else:
            failures[c] = _error_message(fut)
            stats_paths.pop(c, None)

    # 4: trajectories, in batches of seconds of work.
    traj_cfg = {k: v for k, v in cfg.to_dict().items() if k in TRAJECTORY_SECTIONS}
    size = cfg.execution.batch_size
    jobs = [dict(waypoints_path=p, fmt=fmt, category=c, batch=b, start=b * size, stop=(b + 1) * size,
                 trajectory_config=traj_cfg, data_root=root)
            for c, p in waypoint_paths.items() for b in range(-(-_count_drawings(p) // size))]
    logger.info("planning %d batches of up to %d drawings on %s", len(jobs), size,
                cfg.execution.dask_address or f"{cfg.execution.workers} process(es)")
    batches = plan_trajectories.with_options(task_runner=planning_runner(cfg.execution))(
        jobs, str(storage["result_storage"])) if jobs else []
    trajectories: dict[str, list[dict[str, Any]]] = {c: [] for c in waypoint_paths}
    for b in batches:
        if "error" in b:
            failures[b["category"]] = f"batch {b['batch']}: {b['error']}"
        else:
            trajectories[b["category"]].append({k: v for k, v in b.items() if k != "state"})
    for c in failures:
        stats_paths.pop(c, None)
        waypoint_paths.pop(c, None)
        trajectories.pop(c, None)

    # 5: HDF5 shards of every valid trajectory, and their manifest.
    batch_paths = sorted(b["path"] for bs in trajectories.values() for b in bs if b["valid"] > 0)
    shard_fut = write_hdf5_shards.with_options(**storage).submit(
        batch_paths, fmt, list(cats), traj_cfg, cfg.to_dict()["split"], cfg.shards.shard_size, root)
    wait([shard_fut])
    dataset = shard_fut.result() if shard_fut.state.is_completed() else {"error": _error_message(shard_fut)}

    # 6: the report.
    report_fut = write_build_report.with_options(**storage).submit(
        stats_paths, waypoint_paths, trajectories, failures, fmt, src, cfg.fingerprint(), root, dataset)
    report_path = report_fut.result()
    first_batches = {c: bs[0]["path"] for c, bs in trajectories.items() if bs and bs[0]["valid"] > 0}
    figure_fut = plot_trajectories.with_options(**storage).submit(first_batches, fmt, root) if first_batches else None
    states = {f"{stage}[{c}]": fut.state.name
              for stage, futs in (("download", downloads), ("ingest", ingests), ("waypoints", scales))
              for c, fut in futs.items()}
    states.update({f"plan[{b['category']}#{b['batch']}]": b["state"] for b in batches})
    states["build-report"] = report_fut.state.name
    states["shards"] = shard_fut.state.name
    figure = None
    if figure_fut is not None:
        wait([figure_fut])
        states["figure-trajectories"] = figure_fut.state.name
        figure = figure_fut.result() if figure_fut.state.is_completed() else None
    result = {"report": report_path, "figure": figure, "dataset": dataset, "waypoints": waypoint_paths, "failures": failures, "task_states": states,
              "trajectories": {c: [b["path"] for b in bs] for c, bs in trajectories.items()},
              "batches": [b for bs in trajectories.values() for b in bs]}
    if "error" in dataset:
        failures["<shards>"] = dataset["error"]
    if failures:
        for c, msg in failures.items():
            logger.error("category %s failed: %s", c, msg)
        raise BuildFailed(f"{len(failures)} categor{'y' if len(failures) == 1 else 'ies'} failed "
                          f"({', '.join(sorted(failures))}); report at {report_path}")
    return result


def _count_drawings(waypoints_path: str) -> int:
    import numpy as np

    with np.load(waypoints_path) as z:
        return int(len(z["offsets"]) - 1)


def _error_message(fut: Any) -> str:
    try:
        fut.result()
    except BaseException as exc:  # noqa: BLE001 - we report every kind of failure
        return f"{type(exc).__name__}: {exc}"
    return f"task ended {fut.state.name}"
