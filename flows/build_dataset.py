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
from collections import deque
from pathlib import Path
from typing import Any, Callable

from prefect import flow, get_run_logger
from prefect.futures import as_completed, wait
from prefect.task_runners import ThreadPoolTaskRunner

from flows import artifacts
from flows.progress import BuildProgress
from tasks.caching import OUTPUTS_KEY, outputs_changed
from tasks.compute_pool import compute_pool
from tasks.ingest import download_raw, ingest_category
from tasks.report import plot_trajectories, write_build_report
from tasks.shards import write_hdf5_shards
from tasks.trajectories import plan_validate_batch
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import ExecutionSection, RunConfig
from trajectory_lib.sketches.quickdraw import check_category, is_remote, sample_source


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
    (tasks/compute_pool.py); no nested flow, whose run costs ~0.3 s before the first task."""
    if execution.dask_address:
        from prefect_dask import DaskTaskRunner

        nested = make_trajectories_on_dask.with_options(task_runner=DaskTaskRunner(address=execution.dask_address))
        return nested(**kwargs)
    with ThreadPoolTaskRunner(max_workers=3 * execution.workers + 2) as runner:
        return pipeline_categories(lambda task, kw: runner.submit(task, kw), **kwargs)


def settle(task: Any, kwargs: dict[str, Any], future: Any) -> Any:
    """A finished future, or the re-run of a cache hit whose output files have changed since it
    was made (another run with other settings rewrote them)."""
    if future.state.name == "Cached" and outputs_changed(future.result()):
        get_run_logger().info("re-running a cached task whose outputs changed since: %s", future.task_run_id)
        future = task.with_options(refresh_cache=True).submit(**kwargs)
        future.wait()
    return future


def submit_all(task: Any, calls: dict[Any, dict[str, Any]]) -> dict[Any, Any]:
    """Submit one task per call, wait, and settle each."""
    futures = {k: task.submit(**kw) for k, kw in calls.items()}
    wait(list(futures.values()))
    return {k: settle(task, calls[k], f) for k, f in futures.items()}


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
                        result_storage: str, piece_size: int = 32) -> dict[str, Any]:
    """Download (an HTTP source) -> ingest (with waypoints) -> batches, pipelined per category: a category's batches
    start planning as soon as its waypoints exist, while later categories are still parsing.
    ``submit_task(task, kwargs)`` submits a task run and returns its future.

    Returns per category the ingest stats and waypoint paths, the batch results, each task's
    final state name and the failures (category -> message)."""
    storage = dict(result_storage=Path(result_storage))
    tasks = {"download": download_raw.with_options(**storage), "ingest": ingest_category.with_options(**storage),
             "plan": plan_validate_batch.with_options(**storage)}
    out: dict[str, Any] = {"ingest": {}, "waypoints": {}, "batches": [], "states": {}, "failures": {}}
    pending: dict[Any, tuple[str, str, Any, dict[str, Any]]] = {}
    # Flow control (local pool only). At most 2 batches per process in flight, so threads stay free
    # for the next categories' preparation. Preparation runs in threads of this process, where
    # concurrent categories only slow each other down (the GIL, and the 2 cores are computing):
    # one category until the first batches exist, then one per process (one more when the
    # batches are about to run dry).
    plan_limit = 2 * processes if processes else 10**9
    remote = is_remote(source)
    todo, plans = deque(categories), deque()
    in_prep = in_plan = n_batches = 0

    def prep_limit() -> int:
        if not processes:
            return 10**9
        if n_batches == 0:
            return 1
        return processes if len(plans) + in_plan >= plan_limit else processes + 1

    def submit(stage: str, name: str, kwargs: dict[str, Any]) -> None:
        pending[submit_task(tasks[stage], kwargs)] = (stage, name, tasks[stage], kwargs)

    def top_up() -> None:
        nonlocal in_prep, in_plan
        while plans and in_plan < plan_limit:
            name, kwargs = plans.popleft()
            # The last batches of the build are cut into pieces, so no process idles at the end;
            # the others stay whole (cutting every batch was not faster: 4 interleaved rounds,
            # README "Orchestration and scale-out").
            last = processes > 0 and not todo and in_prep == 0 and len(plans) < processes
            submit("plan", name, {**kwargs, "piece_size": piece_size if last else batch_size})
            in_plan += 1
        while todo and in_prep < prep_limit():
            c = todo.popleft()
            if remote:
                submit("download", c, dict(source=source, fmt=fmt, category=c, data_root=data_root))
            else:  # a local file: the ingest copies it (no download task run on the critical path)
                submit("ingest", c, ingest_kwargs(c, raw_path=None, source=source))
            in_prep += 1

    def ingest_kwargs(category: str, raw_path: str | None, source: str | None = None) -> dict[str, Any]:
        return dict(raw_path=raw_path, fmt=fmt, category=category, ingest=ingest, label=categories.index(category),
                    canvas=canvas, pen=pen, data_root=data_root, source=source)

    progress = BuildProgress(get_run_logger())
    top_up()
    while pending:
        future = next(iter(as_completed(list(pending))))
        future.wait()  # as_completed can yield before the future holds its final state
        stage, name, task, kwargs = pending.pop(future)
        future = settle(task, kwargs, future)
        category = kwargs["category"]
        out["states"][f"{stage}[{name}]"] = future.state.name
        ok = future.state.is_completed()
        if stage == "plan":
            in_plan -= 1
        elif stage == "ingest" or not ok:
            in_prep -= 1
        if not ok:
            out["failures"].setdefault(category, (f"batch {kwargs['batch']}: " if stage == "plan" else "")
                                       + _error_message(future))
        elif stage == "download":
            submit("ingest", category, ingest_kwargs(category, raw_path=future.result()["path"]))
        elif stage == "ingest":
            out["ingest"][category] = future.result()
            path = future.result()["waypoints"]
            digest = future.result()[OUTPUTS_KEY][path]  # checked by settle() on a cache hit
            out["waypoints"][category] = path
            n_drawings = _count_drawings(path)
            progress.add_drawings(n_drawings)
            for b in range(-(-n_drawings // batch_size)):
                plans.append((f"{category}#{b}", dict(
                    waypoints_path=path, waypoints_sha256=digest, fmt=fmt, category=category, batch=b, start=b * batch_size,
                    stop=(b + 1) * batch_size, trajectory_config=trajectory_config, data_root=data_root,
                    processes=processes)))
                n_batches += 1
        else:
            out["batches"].append(future.result())
            progress.batch_done(future.result()["drawings"], future.result()["valid"])
        top_up()
    progress.close()
    get_run_logger().info("%d categories, %d planning batches of up to %d drawings", len(categories), n_batches,
                          batch_size)
    return out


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
    fmt = cfg.ingest.format
    cats = [check_category(c) for c in cfg.ingest.categories]
    logger = get_run_logger()
    src = source or str(sample_source())
    root = str(catalog.data_root)
    storage = dict(result_storage=Path(catalog.path("task_results")))
    ingest_cfg = {"per_class": cfg.ingest.per_class, "max_line_bytes": cfg.ingest.max_line_bytes,
                  "rdp_epsilon": cfg.ingest.rdp_epsilon, "augment": cfg.ingest.augment,
                  "augment_rotation_deg": cfg.ingest.augment_rotation_deg,
                  "augment_scale": list(cfg.ingest.augment_scale)}
    canvas, pen = cfg.to_dict()["canvas"], cfg.to_dict()["pen"]
    logger.info("build-dataset: %d categories (%s) from %s into %s", len(cats), fmt, src, root)
    failures: dict[str, str] = {}
    states: dict[str, str] = {}

    # 1. download; 2. parse, validate, quarantine, de-duplicate, cap; 3. canvas waypoints;
    # 4. trajectories in batches of seconds of work: pipelined per category.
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
    logger.info("planning in batches of up to %d drawings on %s", execution.batch_size,
                execution.dask_address or f"{execution.workers} local process(es)")
    made = make_trajectories(
        execution, source=src, fmt=fmt, categories=cats, ingest=ingest_cfg, canvas=canvas, pen=pen,
        trajectory_config=traj_cfg, batch_size=execution.batch_size, processes=processes, data_root=root,
        result_storage=str(storage["result_storage"]), piece_size=execution.piece_size)
    states.update(made["states"])
    failures.update(made["failures"])
    stats_paths = {c: r["ingest_stats"] for c, r in made["ingest"].items() if c in made["waypoints"]}
    waypoint_paths = dict(made["waypoints"])
    trajectories: dict[str, list[dict[str, Any]]] = {c: [] for c in waypoint_paths}
    for b in sorted(made["batches"], key=lambda r: (r["category"], r["batch"])):
        trajectories[b["category"]].append(b)
    for c in failures:
        stats_paths.pop(c, None)
        waypoint_paths.pop(c, None)
        trajectories.pop(c, None)

    # 5: HDF5 shards of every valid trajectory, and their manifest. Only a complete build is
    # published: with a failed category the dataset would lose that class, so the last good
    # published dataset stays as it is (a smaller task list is a choice made with --categories).
    batch_paths = sorted(b["path"] for bs in trajectories.values() for b in bs if b["valid"] > 0)
    if failures:
        dataset: dict[str, Any] = {"published": False, "reason": f"{len(failures)} of {len(cats)} categories failed; "
                                   "the published dataset was left as it was",
                                   "previous_version": _published_version(catalog, fmt)}
        states["shards"] = "Skipped"
    else:
        shard_fut = submit_all(write_hdf5_shards.with_options(**storage), {"shards": dict(
            batch_paths=batch_paths, fmt=fmt, tasks=list(cats), config=traj_cfg,
            split_fractions=cfg.to_dict()["split"], shard_size=cfg.shards.shard_size, data_root=root)})["shards"]
        states["shards"] = shard_fut.state.name
        dataset = ({"published": True, **shard_fut.result()} if shard_fut.state.is_completed()
                   else {"published": False, "error": _error_message(shard_fut),
                         "previous_version": _published_version(catalog, fmt)})

    # 6: the report; 7: a figure of example trajectories.
    report_fut = submit_all(write_build_report.with_options(**storage), {"report": dict(
        stats_paths=stats_paths, waypoint_paths=waypoint_paths, trajectories=trajectories, failures=failures,
        fmt=fmt, source=src, config_fingerprint=cfg.fingerprint(), data_root=root, dataset=dataset)})["report"]
    states["build-report"] = report_fut.state.name
    report_path = report_fut.result()["path"]
    artifacts.build_report(json.loads(Path(report_path).read_text()))  # also when a category failed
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
        cats_failed = sorted(c for c in failures if c != "<shards>")
        parts = ([f"{len(cats_failed)} categor{'y' if len(cats_failed) == 1 else 'ies'} failed ({', '.join(cats_failed)})"]
                 if cats_failed else [])
        if "<shards>" in failures:
            parts.append(f"the dataset was not published: {failures['<shards>']}")
        raise BuildFailed(f"{'; '.join(parts)}; report at {report_path}")
    return result


def _published_version(catalog: Catalog, fmt: str) -> str | None:
    try:
        return json.loads(catalog.path("shard_manifest", format=fmt).read_text())["dataset_version"]
    except (OSError, ValueError, KeyError):
        return None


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
