"""Flow ``build-dataset``: Quick, Draw! files -> validated records -> canvas waypoints -> report.

Steps, per category, pipelined (a category's batches start planning while later categories still
download and parse; on a Dask cluster in the nested flow ``make-trajectories``):
1. download the category file (network retries live only here; a local file is copied by step 2);
2. parse, validate and quarantine; de-duplicate; apply the per-class cap;
3. scale the strokes to canvas waypoints in the world frame (2 and 3 are one task, ``ingest``);
4. plan and validate trajectories in batches: the tasks run in threads and compute in a local
   pool of ``run.execution.workers`` processes (tasks/compute_pool.py), or all tasks run on the
   Dask cluster at ``run.execution.dask_address``;
then 5. write the HDF5 shards and manifest, 6. the build report and 7. a figure of examples.
Every task is cached across runs (content of its input files + library code + parameters),
with results persisted under the data root, so a rerun after a failure resumes.
A category whose file is bad fails alone; the report names it and the flow ends Failed.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any, Callable

from prefect import flow, get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from flows import artifacts
from flows.category_pipeline import CategoryPipeline
from flows.settling import error_message, submit_all
from tasks.compute_pool import compute_pool
from tasks.report import plot_trajectories, write_build_report
from tasks.shards import write_hdf5_shards
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import ExecutionSection, RunConfig
from trajectory_lib.sketches.quickdraw import check_category, sample_source


class BuildFailed(RuntimeError):
    """Some categories failed; the report was still written."""


def resolve_config(catalog: Catalog, fmt: str | None = None, categories: list[str] | None = None,
                   per_class: int | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> RunConfig:
    return RunConfig.resolve(catalog.run_defaults, fmt, categories, per_class, overrides)


def make_trajectories(execution: ExecutionSection, **kwargs: Any) -> dict[str, Any]:
    """Run the per-category pipeline (:func:`pipeline_categories`) where the execution section says.

    On an existing Dask cluster: a nested flow ``make-trajectories`` with prefect-dask's task
    runner, so every task runs on the cluster. Locally: the tasks run in threads of this flow
    run (one per batch in flight, 2 per process, plus the categories in preparation, <= 1 more
    than processes), with the batches computing in the local process pool
    (tasks/compute_pool.py), or with ``workers`` 0 in this process, one batch at a time; no nested
    flow, whose run costs ~0.3 s before the first task."""
    if execution.dask_address:
        from prefect_dask import DaskTaskRunner

        nested = make_trajectories_on_dask.with_options(task_runner=DaskTaskRunner(address=execution.dask_address))
        return nested(**kwargs)
    slots = max(execution.workers, 1)  # batches computing at once (workers 0: one, in this process)
    with ThreadPoolTaskRunner(max_workers=3 * slots + 2) as runner:
        return pipeline_categories(lambda task, kw: runner.submit(task, kw), **kwargs, slots=slots)


@flow(name="make-trajectories")
def make_trajectories_on_dask(source: str, fmt: str, categories: list[str], ingest: dict[str, Any],
                              canvas: dict[str, Any], pen: dict[str, Any], trajectory_config: dict[str, Any],
                              batch_size: int, processes: int, data_root: str, result_storage: str,
                              piece_size: int = 32) -> dict[str, Any]:
    """:func:`pipeline_categories` with this flow's task runner (a Dask cluster's)."""
    return pipeline_categories(lambda task, kw: task.submit(**kw), source, fmt, categories, ingest, canvas, pen,
                               trajectory_config, batch_size, processes, data_root, result_storage, piece_size)


def pipeline_categories(submit_task: Callable[[Any, dict[str, Any]], Any], source: str, fmt: str,
                        categories: list[str], ingest: dict[str, Any], canvas: dict[str, Any], pen: dict[str, Any],
                        trajectory_config: dict[str, Any], batch_size: int, processes: int, data_root: str,
                        result_storage: str, piece_size: int = 32, slots: int | None = None) -> dict[str, Any]:
    """Download -> ingest -> planning batches, pipelined per category (flows/category_pipeline.py).
    ``submit_task(task, kwargs)`` submits a task run and returns its future; ``slots``: batches
    that compute at once (None: as many as are ready, on a Dask cluster)."""
    return CategoryPipeline(submit_task, source, fmt, categories, ingest, canvas, pen, trajectory_config, batch_size,
                            processes, data_root, result_storage, piece_size, slots).run()


@flow(name="build-dataset", task_runner=ThreadPoolTaskRunner(max_workers=2), log_prints=False)
def build_dataset(source: str | None = None, format: str | None = None, categories: list[str] | None = None,
                  per_class: int | None = None, data_root: str | None = None,
                  overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Build the dataset; returns the report path and each task run's final state name.

    ``overrides`` replaces single run-configuration fields, e.g.
    ``{"execution": {"workers": 1}, "planning": {"force_ompl": True}}``.
    """
    # parameters from a deployment get the CLI's checks, before anything starts
    catalog = Catalog.load(data_root)
    cfg = resolve_config(catalog, format, categories, per_class, overrides)
    cats = [check_category(c) for c in cfg.ingest.categories]
    src = source or str(sample_source())
    get_run_logger().info("build-dataset: %d categories (%s) from %s into %s", len(cats), cfg.ingest.format, src,
                          catalog.data_root)
    # 1. download; 2. parse, validate, quarantine, de-duplicate, cap; 3. canvas waypoints;
    # 4. trajectories in batches of seconds of work: pipelined per category
    made = _trajectories(catalog, cfg, cats, src)
    states, failures = dict(made["states"]), dict(made["failures"])
    built = _ok_categories(made, failures)
    # 5. HDF5 shards and manifest: a new dataset version, published only when complete
    dataset = _publish(catalog, cfg, cats, built["trajectories"], failures, states)
    # 6. the report; 7. a figure of example trajectories
    report_path, figure = _report(catalog, cfg, src, built, failures, dataset, states)
    result = {"report": report_path, "figure": figure, "dataset": dataset, "waypoints": built["waypoints"],
              "failures": failures, "task_states": states,
              "trajectories": {c: [b["path"] for b in bs] for c, bs in built["trajectories"].items()},
              "batches": [b for bs in built["trajectories"].values() for b in bs]}
    if "error" in dataset:
        failures["<shards>"] = dataset["error"]
    if failures:
        raise BuildFailed(_failure_line(failures, report_path))
    return result


def _trajectories(catalog: Catalog, cfg: RunConfig, cats: list[str], src: str) -> dict[str, Any]:
    """Steps 1-4 where the execution section says (local process pool or a Dask cluster)."""
    traj_cfg = cfg.trajectory_dict()
    execution = cfg.execution
    processes = 0 if execution.dask_address else execution.workers
    if processes:
        # Start the pool now, in the background: its first process start waits until the forkserver
        # has imported the library and loaded the compiled kernels (seconds; more on a first run,
        # which compiles them), and the categories' ingest need not wait for that. The first
        # batch does (compute_pool's lock).
        threading.Thread(target=compute_pool, args=(processes, json.dumps(traj_cfg, sort_keys=True)),
                         name="compute-pool-start", daemon=True).start()
    get_run_logger().info("planning in batches of up to %d drawings %s", execution.batch_size,
                          f"on {execution.dask_address}" if execution.dask_address else
                          f"on {processes} local process(es)" if processes else "in this process")
    ingest = {"per_class": cfg.ingest.per_class, "max_line_bytes": cfg.ingest.max_line_bytes,
              "rdp_epsilon": cfg.ingest.rdp_epsilon, "augment": cfg.ingest.augment,
              "augment_rotation_deg": cfg.ingest.augment_rotation_deg, "augment_scale": list(cfg.ingest.augment_scale),
              "augment_stretch": cfg.ingest.augment_stretch}
    return make_trajectories(
        execution, source=src, fmt=cfg.ingest.format, categories=cats, ingest=ingest, canvas=cfg.to_dict()["canvas"],
        pen=cfg.to_dict()["pen"], trajectory_config=traj_cfg, batch_size=execution.batch_size, processes=processes,
        data_root=str(catalog.data_root), result_storage=str(catalog.path("task_results")),
        piece_size=execution.piece_size)


def _ok_categories(made: dict[str, Any], failures: dict[str, str]) -> dict[str, dict[str, Any]]:
    """Ingest stats, waypoints and batches (in order) of the categories that did not fail."""
    stats = {c: r["ingest_stats"] for c, r in made["ingest"].items() if c in made["waypoints"] and c not in failures}
    waypoints = {c: p for c, p in made["waypoints"].items() if c not in failures}
    trajectories: dict[str, list[dict[str, Any]]] = {c: [] for c in waypoints}
    for b in sorted(made["batches"], key=lambda r: (r["category"], r["batch"])):
        if b["category"] in trajectories:
            trajectories[b["category"]].append(b)
    return {"stats": stats, "waypoints": waypoints, "trajectories": trajectories}


def _publish(catalog: Catalog, cfg: RunConfig, cats: list[str], trajectories: dict[str, list[dict[str, Any]]],
             failures: dict[str, str], states: dict[str, str]) -> dict[str, Any]:
    """Step 5. Only a complete build is published: with a failed category the dataset would lose
    that class, so the last good published version stays current (a smaller task list is a
    choice made with --categories)."""
    fmt = cfg.ingest.format
    if failures:
        states["shards"] = "Skipped"
        return {"published": False, "reason": f"{len(failures)} of {len(cats)} categories failed; "
                "the published dataset was left as it was", "previous_version": _published_version(catalog, fmt)}
    batch_paths = sorted(b["path"] for bs in trajectories.values() for b in bs if b["valid"] > 0)
    shard_fut = submit_all(write_hdf5_shards.with_options(result_storage=catalog.path("task_results")), {"shards": dict(
        batch_paths=batch_paths, fmt=fmt, tasks=list(cats), config=cfg.trajectory_dict(),
        split_fractions=cfg.to_dict()["split"], shard_size=cfg.shards.shard_size,
        data_root=str(catalog.data_root))})["shards"]
    states["shards"] = shard_fut.state.name
    if shard_fut.state.is_completed():
        return {"published": True, **shard_fut.result()}
    return {"published": False, "error": error_message(shard_fut), "previous_version": _published_version(catalog, fmt)}


def _report(catalog: Catalog, cfg: RunConfig, src: str, built: dict[str, dict[str, Any]], failures: dict[str, str],
            dataset: dict[str, Any], states: dict[str, str]) -> tuple[str, str | None]:
    """Steps 6-7: the build report (file and Prefect artifact) and the figure; their paths."""
    fmt, root = cfg.ingest.format, str(catalog.data_root)
    storage = dict(result_storage=catalog.path("task_results"))
    report_fut = submit_all(write_build_report.with_options(**storage), {"report": dict(
        stats_paths=built["stats"], waypoint_paths=built["waypoints"], trajectories=built["trajectories"],
        failures=failures, fmt=fmt, source=src, config_fingerprint=cfg.fingerprint(), data_root=root,
        dataset=dataset, augment=cfg.ingest.augment)})["report"]
    states["build-report"] = report_fut.state.name
    report_path = report_fut.result()["path"]
    artifacts.build_report(json.loads(Path(report_path).read_text()))  # also when a category failed
    first_batches = {c: bs[0]["path"] for c, bs in built["trajectories"].items() if bs and bs[0]["valid"] > 0}
    if not first_batches:
        return report_path, None
    figure_fut = submit_all(plot_trajectories.with_options(**storage), {"figure": dict(
        batch_paths=first_batches, fmt=fmt, data_root=root)})["figure"]
    states["figure-trajectories"] = figure_fut.state.name
    return report_path, (figure_fut.result()["path"] if figure_fut.state.is_completed() else None)


def _failure_line(failures: dict[str, str], report_path: str) -> str:
    logger = get_run_logger()
    for c, msg in failures.items():
        logger.error("category %s failed: %s", c, msg)
    cats_failed = sorted(c for c in failures if c != "<shards>")
    parts = ([f"{len(cats_failed)} categor{'y' if len(cats_failed) == 1 else 'ies'} failed ({', '.join(cats_failed)})"]
             if cats_failed else [])
    if "<shards>" in failures:
        parts.append(f"the dataset was not published: {failures['<shards>']}")
    return f"{'; '.join(parts)}; report at {report_path}"


def _published_version(catalog: Catalog, fmt: str) -> str | None:
    try:
        return json.loads(catalog.path("shard_manifest", format=fmt).read_text())["dataset_version"]
    except (OSError, ValueError, KeyError):
        return None
