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

from tasks.caching import outputs_changed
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


def submit_all(task: Any, calls: dict[Any, dict[str, Any]]) -> dict[Any, Any]:
    """Submit one task per call and wait. A cache hit whose output files have changed since it
    was made (another run with other settings rewrote them) runs again with refresh_cache."""
    futures = {k: task.submit(**kw) for k, kw in calls.items()}
    wait(list(futures.values()))
    stale = [k for k, f in futures.items() if f.state.name == "Cached" and outputs_changed(f.result())]
    if stale:
        get_run_logger().info("re-running %d cached task(s) whose outputs changed since", len(stale))
        fresh = task.with_options(refresh_cache=True)
        futures.update({k: fresh.submit(**calls[k]) for k in stale})
        wait([futures[k] for k in stale])
    return futures


@flow(name="plan-trajectories")
def plan_trajectories(jobs: list[dict[str, Any]], result_storage: str) -> list[dict[str, Any]]:
    """Run the batch tasks; returns one dict per job: the task's result or its error."""
    futures = submit_all(plan_validate_batch.with_options(result_storage=Path(result_storage)), dict(enumerate(jobs)))
    out = []
    for i, job in enumerate(jobs):
        fut = futures[i]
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
    failures: dict[str, str] = {}
    states: dict[str, str] = {}

    def collect(stage: str, futures: dict[str, Any]) -> dict[str, Any]:
        """Results of the categories whose task completed; failures recorded with their message."""
        ok = {}
        for c, fut in futures.items():
            states[f"{stage}[{c}]"] = fut.state.name
            if fut.state.is_completed():
                ok[c] = fut.result()
            else:
                failures.setdefault(c, _error_message(fut))
        return ok

    # 1. download; 2. parse, validate, quarantine, de-duplicate, cap; 3. canvas waypoints.
    downloads = collect("download", submit_all(download_raw.with_options(**storage), {
        c: dict(source=src, fmt=fmt, category=c, data_root=root) for c in cats}))
    ingests = collect("ingest", submit_all(ingest_category.with_options(**storage), {
        c: dict(raw_path=d["path"], fmt=fmt, category=c, ingest=ingest_cfg, data_root=root)
        for c, d in downloads.items()}))
    scales = collect("waypoints", submit_all(scale_waypoints.with_options(**storage), {
        c: dict(drawings_path=r["drawings"], fmt=fmt, category=c, label=cats.index(c), canvas=canvas, pen=pen,
                data_root=root) for c, r in ingests.items()}))
    stats_paths = {c: r["ingest_stats"] for c, r in ingests.items() if c in scales}
    waypoint_paths = {c: r["path"] for c, r in scales.items()}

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
        states[f"plan[{b['category']}#{b['batch']}]"] = b["state"]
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
    shard_fut = submit_all(write_hdf5_shards.with_options(**storage), {"shards": dict(
        batch_paths=batch_paths, fmt=fmt, tasks=list(cats), config=traj_cfg, split_fractions=cfg.to_dict()["split"],
        shard_size=cfg.shards.shard_size, data_root=root)})["shards"]
    states["shards"] = shard_fut.state.name
    dataset = shard_fut.result() if shard_fut.state.is_completed() else {"error": _error_message(shard_fut)}

    # 6: the report; 7: a figure of example trajectories.
    report_fut = submit_all(write_build_report.with_options(**storage), {"report": dict(
        stats_paths=stats_paths, waypoint_paths=waypoint_paths, trajectories=trajectories, failures=failures,
        fmt=fmt, source=src, config_fingerprint=cfg.fingerprint(), data_root=root, dataset=dataset)})["report"]
    states["build-report"] = report_fut.state.name
    report_path = report_fut.result()["path"]
    first_batches = {c: bs[0]["path"] for c, bs in trajectories.items() if bs and bs[0]["valid"] > 0}
    figure = None
    if first_batches:
        figure_fut = submit_all(plot_trajectories.with_options(**storage), {"figure": dict(
            batch_paths=first_batches, fmt=fmt, data_root=root)})["figure"]
        states["figure-trajectories"] = figure_fut.state.name
        figure = figure_fut.result()["path"] if figure_fut.state.is_completed() else None
    result = {"report": report_path, "figure": figure, "dataset": dataset, "waypoints": waypoint_paths,
              "failures": failures, "task_states": states,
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
