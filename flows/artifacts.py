"""Results as Prefect artifacts, linked to the flow run that made them, so `prefect artifact ls`
and the UI's Artifacts tab show what a (deployment) run produced without touching its files.

Keys (one artifact history per key; ``<format>`` is the dataset's, simplified or raw):

    build-report-<format>       table: one row per category (counts, valid, rejected, status)
    table2-<format>             table: Table 2 rows, ours beside the paper's (table2.parquet's values)
    table2-<format>-report      markdown: Table 2 in the paper's layout, one table per recipe
    feasibility-<format>        table: a generation run's summary (rate, reasons, timing)
    feasibility-study-<format>  table: a feasibility study's rate per task x source x setting
    generation-quality-<format> table: a study's generation-quality rows (all tasks, per source)

Artifacts are made in the flow, never in cached tasks, so a run whose steps were all cached
still shows its results. Outside a flow run (a plain function call) nothing is created.
"""

from __future__ import annotations

import math
from typing import Any

import pandas as pd


def _in_flow_run() -> bool:
    from prefect.context import FlowRunContext

    return FlowRunContext.get() is not None


def _jsonable(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):  # numpy scalars
        return _jsonable(v.item())
    if isinstance(v, (dict, list, tuple)):
        return str(v)
    return v


def _table(key: str, rows: list[dict[str, Any]], description: str) -> str | None:
    if not _in_flow_run():
        return None
    from prefect.artifacts import create_table_artifact

    clean = [{k: _jsonable(v) for k, v in r.items()} for r in rows]
    return str(create_table_artifact(clean, key=key, description=description))


def build_report(report: dict[str, Any]) -> str | None:
    rows = []
    for cat, c in report["categories"].items():
        rows.append({"category": cat, "status": c["status"], **{k: c.get(k) for k in (
            "lines", "accepted", "quarantined", "duplicates", "capped", "planned", "valid", "rejected",
            "transits_ompl", "max_tip_error_mm")}, "error": c.get("error", "")})
    ds = report.get("dataset") or {}
    published = (f"published dataset {ds.get('dataset_version')} ({ds.get('n_trajectories')} trajectories)"
                 if ds.get("published") else f"not published ({ds.get('error') or ds.get('reason', 'a category failed')})")
    return _table(f"build-report-{report['format']}", rows,
                  f"build-dataset ({report['format']}): {published}; counts reconcile: {report['reconciles']}")


def table2(table2_path: str, split: str, dataset_version: str, data_format: str) -> dict[str, str | None]:
    """The table artifact (records, unrounded) and the markdown one (the paper's layout)."""
    from trajectory_lib.evaluation import table2 as t2

    df = pd.read_parquet(table2_path)
    if not _in_flow_run():
        return {"table": None, "markdown": None}
    from prefect.artifacts import create_markdown_artifact

    key = f"table2-{data_format}"
    table = _table(key, t2.rows(df, split), f"Table 2 ({split} command paths, clean input), dataset "
                                             f"{dataset_version}: ours beside the paper's, cm; from {table2_path}")
    md = create_markdown_artifact(t2.markdown(df, split, dataset_version), key=f"{key}-report",
                                  description=f"Table 2 in the paper's layout, dataset {dataset_version}")
    return {"table": table, "markdown": str(md)}


def generation(summaries: list[dict[str, Any]], data_format: str) -> str | None:
    keep = ("task", "source", "seed", "repair", "pen_compliance_mm", "n", "feasible", "feasibility_rate",
            "reasons", "median_duration_s", "median_tip_correction_mm", "model", "model_version")
    rows = [{k: s.get(k) for k in keep if k in s} for s in summaries]
    task = summaries[-1].get("task", "") if summaries else ""
    return _table(f"feasibility-{data_format}", rows, f"generation of {task}: feasibility as decoded and repaired")


def feasibility_study(result: dict[str, Any], data_format: str) -> str | None:
    from trajectory_lib.generation.study import rate_table

    wide = rate_table(result["rows"])
    m = result["model"]
    return _table(f"feasibility-study-{data_format}", wide.to_dict("records"),
                  f"feasibility study of {m['model']} v{m.get('model_version')}: rate per task and source, as "
                  f"decoded / repaired at each pen compliance (mm); {result.get('n_exported', 0)} drawings exported")


def generation_quality(result: dict[str, Any], data_format: str) -> str | None:
    from trajectory_lib.evaluation.generation_quality import summary

    m = result["model"]
    return _table(f"generation-quality-{data_format}", summary(result["quality"]).to_dict("records"),
                  f"generation quality of {m['model']} v{m.get('model_version')} (all tasks; per task in "
                  f"{result['quality_table']}): recognised by the dataset's recogniser, diversity and memorisation "
                  f"against real test drawings, Fréchet distance in the recogniser's features, feasible after repair")
