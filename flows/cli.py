"""``flow``: the project's command line.

Usage::

    flow run build-dataset [--source URL|DIR] [--format simplified|raw] [--categories a,b]
                           [--per-class N] [--data-root DIR] [--report PATH]
    flow stack up [--port 4200] [--data-root DIR]   # Prefect server + work pool + deployments + worker
    flow stack down
    flow stack status

``flow run ...`` runs the flow in this process: against the server in ``PREFECT_API_URL`` when
set (``flow stack up`` sets it in the Prefect profile), otherwise on a temporary local API.
Without ``--source`` the embedded real sample (8 categories, CC BY 4.0) is used: no network.
Exit status: 0 ok, 1 a stage failed (the report says which), 2 bad arguments.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path
from typing import Any

# Quiet, offline-friendly Prefect defaults; the user's environment wins.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flow", description="trajectory_lib pipeline")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a flow").add_subparsers(dest="flow_name", required=True)
    b = run.add_parser("build-dataset", help="download, validate, scale to waypoints, report")
    b.add_argument("--source", help="base URL, file:// URL or folder of <category>.ndjson files "
                                    "(default: the embedded sample)")
    b.add_argument("--format", choices=("simplified", "raw"), help="Quick-Draw file format")
    b.add_argument("--categories", type=_csv, help="comma-separated categories (default: the 8 tasks)")
    b.add_argument("--per-class", type=int, help="cap per category (deterministic by key_id hash)")
    b.add_argument("--data-root", help="data root (default: $TRAJECTORY_DATA_ROOT or ./data)")
    b.add_argument("--report", help="also copy the build report here")

    stack = sub.add_parser("stack", help="local Prefect stack").add_subparsers(dest="stack_cmd", required=True)
    up = stack.add_parser("up", help="start server, pool, deployments and a 2-slot worker")
    up.add_argument("--port", type=int, default=4200)
    up.add_argument("--data-root", help="data root the deployments write to")
    stack.add_parser("down", help="stop what `stack up` started")
    stack.add_parser("status", help="show what is running")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "run" and args.flow_name == "build-dataset":
        return _run_build_dataset(args)
    if args.command == "stack":
        from flows import stack

        return {"up": lambda: stack.up(port=args.port, data_root=args.data_root),
                "down": stack.down, "status": stack.status}[args.stack_cmd]()
    raise AssertionError(args)


def _run_build_dataset(args: argparse.Namespace) -> int:
    from flows.build_dataset import BuildFailed, build_dataset
    from trajectory_lib.catalog import Catalog
    from trajectory_lib.quickdraw import InvalidCategoryError, check_category

    try:
        for c in args.categories or []:
            check_category(c)
    except InvalidCategoryError as exc:
        print(f"flow: {exc}", file=sys.stderr)
        return 2
    catalog = Catalog.load(args.data_root)
    fmt = args.format or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    status = 0
    result: dict[str, Any] = {}
    try:
        result = build_dataset(source=args.source, format=args.format, categories=args.categories,
                               per_class=args.per_class, data_root=str(catalog.data_root))
    except BuildFailed as exc:
        print(f"flow: {exc}", file=sys.stderr)
        status = 1
    report_path = catalog.path("build_report", format=fmt)
    if not report_path.exists():
        return status or 1
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(report_path, args.report)
    _print_summary(report_path, result.get("task_states", {}))
    return status


def _print_summary(report_path: Path, task_states: dict[str, str]) -> None:
    import json

    from rich.console import Console
    from rich.table import Table

    rep = json.loads(report_path.read_text())
    table = Table(title=f"build-dataset ({rep['format']})")
    cols = ("lines", "accepted", "quarantined", "duplicates", "capped", "blank_lines", "waypoint_drawings")
    table.add_column("category")
    table.add_column("status")
    for c in cols:
        table.add_column(c.replace("_", " "), justify="right")
    table.add_column("quarantine reasons")
    for cat, row in rep["categories"].items():
        if row["status"] != "ok":
            table.add_row(cat, f"[red]{row['status']}[/red]", *[""] * len(cols), row.get("error", "")[:80])
            continue
        reasons = ", ".join(f"{k} {v}" for k, v in row["quarantine_reasons"].items())
        table.add_row(cat, "ok", *[str(row[c]) for c in cols], reasons)
    tot = rep["totals"]
    table.add_row("total", "", *[str(tot.get(c, "")) if c in tot else "" for c in cols],
                  ", ".join(f"{k} {v}" for k, v in tot["quarantine_reasons"].items()), style="bold")
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    if task_states:
        counts: dict[str, int] = {}
        for s in task_states.values():
            counts[s] = counts.get(s, 0) + 1
        console.print("tasks: " + ", ".join(f"{n} {s.lower()}" for s, n in sorted(counts.items())))
    console.print(f"counts reconcile: {rep['reconciles']}; report: {report_path}")


if __name__ == "__main__":
    sys.exit(main())
