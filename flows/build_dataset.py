"""Flow ``build-dataset``: Quick, Draw! files -> validated records -> canvas waypoints -> report.

Steps, per category (categories run concurrently):
1. download the category file (network retries live only here);
2. parse, validate and quarantine; de-duplicate; apply the per-class cap;
3. scale the strokes to canvas waypoints in the world frame;
then 4. write the build report.
Every task is cached across runs (content of its input files + library code + parameters),
with results persisted under the data root, so a rerun after a failure resumes.
A category whose file is bad fails alone; the report names it and the flow ends Failed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.futures import wait
from prefect.task_runners import ThreadPoolTaskRunner

from tasks.ingest import download_raw, ingest_category, scale_waypoints
from tasks.report import write_build_report
from trajectory_lib.catalog import Catalog
from trajectory_lib.config import RunConfig
from trajectory_lib.quickdraw import check_category, sample_source


class BuildFailed(RuntimeError):
    """Some categories failed; the report was still written."""


def resolve_config(catalog: Catalog, fmt: str | None, categories: list[str] | None,
                   per_class: int | None) -> RunConfig:
    cfg = RunConfig.from_dict(catalog.run_defaults)
    return cfg.with_overrides(ingest={"format": fmt, "categories": tuple(categories) if categories else None,
                                      "per_class": per_class})


@flow(name="build-dataset", task_runner=ThreadPoolTaskRunner(max_workers=2), log_prints=False)
def build_dataset(source: str | None = None, format: str | None = None, categories: list[str] | None = None,
                  per_class: int | None = None, data_root: str | None = None) -> dict[str, Any]:
    """Build the dataset; returns the report path and each task run's final state name."""
    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    cfg = resolve_config(catalog, format, categories, per_class)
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

    # 4: the report.
    report_fut = write_build_report.with_options(**storage).submit(
        stats_paths, waypoint_paths, failures, fmt, src, cfg.fingerprint(), root)
    report_path = report_fut.result()
    states = {f"{stage}[{c}]": fut.state.name
              for stage, futs in (("download", downloads), ("ingest", ingests), ("waypoints", scales))
              for c, fut in futs.items()}
    states["build-report"] = report_fut.state.name
    result = {"report": report_path, "waypoints": waypoint_paths, "failures": failures, "task_states": states}
    if failures:
        for c, msg in failures.items():
            logger.error("category %s failed: %s", c, msg)
        raise BuildFailed(f"{len(failures)} categor{'y' if len(failures) == 1 else 'ies'} failed "
                          f"({', '.join(sorted(failures))}); report at {report_path}")
    return result


def _error_message(fut: Any) -> str:
    try:
        fut.result()
    except BaseException as exc:  # noqa: BLE001 - we report every kind of failure
        return f"{type(exc).__name__}: {exc}"
    return f"task ended {fut.state.name}"
