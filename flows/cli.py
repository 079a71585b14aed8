"""``flow``: the project's command line.

Usage::

    flow run pipeline [build-dataset and train options]   # the main job: build, train, evaluate
    flow run build-dataset [--source URL|DIR] [--format simplified|raw] [--categories a,b]
                           [--per-class N] [--augment K] [--data-root DIR] [--report PATH]
    flow run train [--latent 16,32,64,128] [--recipe fit,paper,task-space,pca] [--epochs N] [--data-root DIR]
    flow run retrain [same options]                     # only where the dataset changed
    flow run evaluate [--models 16,32,64,128 | --model-uri URI] [--recipe fit,pca] [--split test]
                      [--data-root DIR] [--dump-samples PATH]   # ISO 9283 tables (Parquet), Table 2
    flow run generate --task NAME [--n 16] [--latent 64 | --model-uri URI] [--from-test K | --prior [KIND]]
                      [--seed S] [--out DIR]            # drawings checked, timed, as a ROS 2 bag
    flow export ros [--split test] [--limit N] [--data-root DIR]   # dataset trajectories as a bag
    flow dataset info [--data-root DIR] [--format simplified|raw]     # counts, version, per-class table
    flow dataset verify [--data-root DIR] [--format simplified|raw]   # checksums, shapes, ranges, splits
    flow run generate --all-tasks [--n 8]               # the feasibility study of Model 64
    flow registry check [--data-root DIR]           # every version's artifacts present and unaltered
    flow stack up [--port 4200] [--data-root DIR]   # Prefect server + work pool + deployments + worker
    flow stack down [--force]
    flow stack status

``flow run ...`` runs the flow in this process: against the server in ``PREFECT_API_URL`` when
set (``flow stack up`` sets it in the Prefect profile), otherwise on a temporary local API.
Without ``--source`` the embedded real sample (8 categories, CC BY 4.0) is used: no network.
Exit status: 0 ok, 1 a stage failed (the report says which) or verify found a problem,
2 bad arguments.
"""

from __future__ import annotations

import argparse
import atexit
import copy
import gc
import os
import shutil
import sys
from pathlib import Path
from typing import Any

# Quiet, offline-friendly Prefect defaults; the user's environment wins.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_LOGGING_LEVEL", "CRITICAL")
@atexit.register  # registered first, so it runs after the other exit handlers
def _skip_final_collections() -> None:
    """The interpreter's final collections skip the objects alive at exit (Prefect's ~1,400
    modules: ~0.25 s of a CLI run's exit); finalizers and exit handlers still run. Not after
    planning in this process (--workers 0): OMPL's bindings (nanobind) would report the objects
    the freeze keeps as leaks, a screen of them."""
    if "ompl._ompl" not in sys.modules:
        gc.freeze()


def _csv(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def versions_line() -> str:
    """``trajectory_lib X (Prefect Y, torch Z, MLflow W)`` from the installed distributions
    (metadata only: nothing heavy is imported)."""
    from importlib.metadata import PackageNotFoundError, version

    from trajectory_lib import __version__

    def of(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "not installed"

    mlflow = of("mlflow-skinny") if of("mlflow") == "not installed" else of("mlflow")
    return f"trajectory_lib {__version__} (Prefect {of('prefect')}, torch {of('torch')}, MLflow {mlflow})"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="flow", description="trajectory_lib pipeline")
    p.add_argument("--version", action="version", version=versions_line(),
                   help="the package's version and those of Prefect, torch and MLflow")
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a flow").add_subparsers(dest="flow_name", required=True)
    from flows.cli_common import add_data_root, subcommand

    b = subcommand(run, "build-dataset", "download, validate, plan, shard: publish a new dataset version",
                   "flow run build-dataset --categories apple,cactus --per-class 300   (default: the embedded sample)")
    b.add_argument("--source", help="base URL, file:// URL or folder of <category>.ndjson files "
                                    "(default: the embedded sample)")
    b.add_argument("--format", choices=("simplified", "raw"), help="Quick-Draw file format")
    b.add_argument("--categories", type=_csv, help="comma-separated categories (default: the 8 tasks)")
    b.add_argument("--per-class", type=int, help="cap per category (deterministic by key_id hash)")
    b.add_argument("--augment", type=int, metavar="K",
                   help="K randomly rotated, scaled and shifted copies of every drawing, each planned and validated "
                        "(split by source drawing; default: the catalog's run.ingest.augment, 0)")
    b.add_argument("--augment-stretch", type=float, metavar="A",
                   help="also scale each copy's two canvas axes apart, by factors uniform in [1-A, 1+A] "
                        "(default: the catalog's run.ingest.augment_stretch, 0)")
    add_data_root(b)
    b.add_argument("--report", help="also copy the build report here")
    b.add_argument("--workers", type=int, help="processes for the planning tasks (default 2; 0: in this process)")
    b.add_argument("--batch-size", type=int, help="drawings per planning task (default 128)")
    b.add_argument("--dask-address", help="run the planning tasks on this Dask scheduler (tcp://host:8786)")
    b.add_argument("--force-ompl", action="store_true", default=None, help="plan every transit with OMPL")
    b.add_argument("--vertical-floor", type=float, metavar="M",
                   help="give the pen's descent and rise steps by length down to M metres above the paper "
                        "(e.g. 0.006; default: the catalog's run.planning.vertical_floor, null: one step)")

    from flows.cli_train import add_train_options

    t = subcommand(run, "train", "train the CVAE on the published dataset; register in MLflow",
                   "flow run train --latent 64 --recipe fit,pca --epochs 30", registry=True, latents=True)
    add_train_options(t)
    r = subcommand(run, "retrain", "train a challenger where the dataset changed since the champion",
                   "flow run retrain --latent 64", registry=True, latents=True)
    add_train_options(r)
    from flows.cli_evaluate import add_evaluate_options

    ev = subcommand(run, "evaluate", "ISO 9283 accuracy / repeatability of the registered models (Table 2)",
                    "flow run evaluate --models 64 --recipe fit,pca", registry=True, latents=True)
    add_evaluate_options(ev)
    from flows.cli_generate import add_generate_parsers

    add_generate_parsers(run, sub)
    pl = subcommand(run, "pipeline", "the main job: build the dataset, train, evaluate, check what Model 64 draws",
                    "flow run pipeline   (the embedded sample, 3 augmented copies, the pen's descent in steps down to 6 mm;\n"
                    "  --latent 16,32,64,128 for the whole Table 2)",
                    registry=True)
    main_job_help = {  # the main job's own defaults (flows/pipeline.py), not build-dataset's
        "augment": "K randomly rotated, scaled and shifted copies of every drawing, each planned and validated "
                   "(default for the main job: 3)",
        "vertical_floor": "give the pen's descent and rise steps by length down to M metres above the paper "
                          "(default for the main job: 0.006, over the catalog's run.planning.vertical_floor)"}
    for action in b._actions:
        if action.option_strings and action.dest != "help":
            if action.dest in main_job_help:
                action = copy.copy(action)
                action.help = main_job_help[action.dest]
            pl._add_action(action)
    add_train_options(pl, with_data_root=False)

    from flows.cli_dataset import add_dataset_parsers

    add_dataset_parsers(sub)

    reg = sub.add_parser("registry", help="the MLflow model registry").add_subparsers(dest="registry_cmd", required=True)
    rc = subcommand(reg, "check", "every registered version: weights and sidecar present, sha256 as logged",
                    "flow registry check", registry=True)
    add_data_root(rc)

    stack = sub.add_parser("stack", help="local Prefect stack").add_subparsers(dest="stack_cmd", required=True)
    up = stack.add_parser("up", help="start server, pool, deployments and a 2-slot worker")
    up.add_argument("--port", type=int, default=4200, help="Prefect server and UI port (default 4200)")
    up.add_argument("--mlflow-port", type=int, default=5000, help="MLflow UI port (default 5000)")
    up.add_argument("--data-root", help="data root the deployments write to")
    down = stack.add_parser("down", help="stop what `stack up` started")
    down.add_argument("--force", action="store_true",
                      help="remove the stack's record even if a process it names still runs")
    stack.add_parser("status", help="show what is running")
    return p


def check_catalog(data_root: str | None) -> str | None:
    """The whole catalog, every section, as the commands will read it: None, or one line naming
    the first bad setting (a recipe whose kernel cannot undo its stride, an unknown recipe, a
    latent size, a generate or evaluate setting)."""
    from trajectory_lib.core.catalog import Catalog, CatalogError
    from trajectory_lib.core.config import ConfigError, RunConfig
    from trajectory_lib.evaluation.config import EvalConfig
    from trajectory_lib.generation.config import GenerateConfig
    from trajectory_lib.model.config import check_train_section

    try:
        catalog = Catalog.load(data_root)
        RunConfig.resolve(catalog.run_defaults)
        check_train_section(catalog.train_defaults)
        EvalConfig.from_dict(catalog.evaluate_defaults)
        GenerateConfig.from_dict(catalog.generate_defaults)
    except (ConfigError, CatalogError, OSError) as exc:
        return f"{exc.args[0] if exc.args else exc} (catalog {_catalog_file()})"
    return None


def _catalog_file() -> str:
    import os

    from trajectory_lib.core.catalog import CATALOG_ENV, default_catalog_path

    return os.environ.get(CATALOG_ENV) or str(default_catalog_path())


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command != "stack" or args.stack_cmd == "up":
        problem = check_catalog(getattr(args, "data_root", None))
        if problem:
            print(f"flow: {problem}", file=sys.stderr)
            return 2
    if args.command not in ("run", "export"):
        return _dispatch(args)
    # Without a configured Prefect API, the temporary server starts now: it gets ready while
    # the arguments and inputs are checked and the flow's modules are imported. An argument
    # error stops it unused (it is still importing then: nothing was written).
    from flows.local_api import discard_local_api, start_local_api

    start_local_api()
    try:
        return _dispatch(args)
    finally:
        discard_local_api()


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "run" and args.flow_name == "build-dataset":
        return _run_build_dataset(args)
    if args.command == "run" and args.flow_name in ("train", "retrain"):
        from flows.cli_train import run_train

        return run_train(args, args.flow_name)
    if args.command == "run" and args.flow_name == "evaluate":
        from flows.cli_evaluate import run_evaluate

        return run_evaluate(args)
    if args.command == "run" and args.flow_name == "generate":
        from flows.cli_generate import run_generate

        return run_generate(args)
    if args.command == "export":
        from flows.cli_generate import run_export

        return run_export(args)
    if args.command == "run" and args.flow_name == "pipeline":
        return _run_pipeline(args)
    if args.command == "registry":
        return _registry_check(args)
    if args.command == "dataset":
        from flows.cli_dataset import run_dataset

        return run_dataset(args)
    if args.command == "stack":
        from flows import stack

        return {"up": lambda: stack.up(port=args.port, data_root=args.data_root, mlflow_port=args.mlflow_port),
                "down": lambda: stack.down(force=args.force), "status": stack.status}[args.stack_cmd]()
    raise AssertionError(args)


def _check_build_args(args: argparse.Namespace, main_job: bool = False) -> str | None:
    """Every argument and the configuration they make (with ``main_job``, the main job's own
    settings over them: flows/pipeline.py), checked before anything is built or run (only the
    temporary Prefect server starts alongside, see ``main``): None, or one line naming what is
    wrong."""
    from trajectory_lib.core.catalog import Catalog, CatalogError
    from trajectory_lib.core.config import ConfigError, RunConfig
    from trajectory_lib.sketches.quickdraw import InvalidCategoryError, check_category, is_remote, local_source_root

    if args.categories is not None and not args.categories:
        return "--categories: an empty list (leave the option out for the catalog's tasks)"
    try:
        catalog = Catalog.load(args.data_root)
        overrides = _build_overrides(args)
        if main_job:
            from flows.pipeline import main_job_overrides

            overrides = main_job_overrides(overrides)
        cfg = RunConfig.resolve(catalog.run_defaults, args.format, args.categories, args.per_class, overrides)
        for c in cfg.ingest.categories:
            check_category(c)
    except (ConfigError, InvalidCategoryError, CatalogError, OSError) as exc:
        return str(exc.args[0]) if exc.args else str(exc)  # KeyError's str() would add quotes
    if args.source and not is_remote(args.source):
        root = local_source_root(args.source)
        if not root.exists():
            return f"--source {args.source}: no such file or folder"
    return None


def _build_overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    return {"execution": {"workers": args.workers, "batch_size": args.batch_size, "dask_address": args.dask_address},
            "planning": {"force_ompl": args.force_ompl, "vertical_floor": args.vertical_floor},
            "ingest": {"augment": args.augment, "augment_stretch": args.augment_stretch}}


def _run_build_dataset(args: argparse.Namespace) -> int:
    problem = _check_build_args(args)
    if problem:
        print(f"flow: {problem}", file=sys.stderr)
        return 2
    from flows.build_dataset import BuildFailed, build_dataset
    from flows.local_api import no_console_traceback, prefect_api
    from trajectory_lib.dataset.shards import IncompleteDataset
    from trajectory_lib.core.catalog import Catalog

    catalog = Catalog.load(args.data_root)
    fmt = args.format or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    status = 0
    result: dict[str, Any] = {}
    report_path = catalog.path("build_report", format=fmt)
    try:
        with prefect_api(), no_console_traceback((BuildFailed, IncompleteDataset)):
            result = build_dataset(source=args.source, format=args.format, categories=args.categories,
                                   per_class=args.per_class, data_root=str(catalog.data_root),
                                   overrides=_build_overrides(args))
    except BuildFailed as exc:
        print(f"flow: {exc}", file=sys.stderr)
        status = 1
    if not report_path.exists():
        print("flow: the build stopped before writing its report", file=sys.stderr)
        return status or 1
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(report_path, args.report)
    _print_summary(report_path, result.get("task_states", {}))
    if result.get("figure"):
        print(f"figure: {result['figure']}")
    return status


def _run_pipeline(args: argparse.Namespace) -> int:
    """The ``pipeline`` flow (build, train, evaluate) on one Prefect API: the build's summary,
    the training table, then Table 2."""
    from flows.cli_train import check_train_cli, print_training

    problem = _check_build_args(args, main_job=True) or check_train_cli(args)
    if problem:
        print(f"flow: {problem}", file=sys.stderr)
        return 2
    from flows.build_dataset import BuildFailed
    from flows.local_api import no_console_traceback, prefect_api
    from trajectory_lib.dataset.shards import IncompleteDataset
    from flows.pipeline import pipeline
    from trajectory_lib.core.catalog import Catalog

    catalog = Catalog.load(args.data_root)
    fmt = args.format or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    report_path = catalog.path("build_report", format=fmt)
    try:
        with prefect_api(), no_console_traceback((BuildFailed, IncompleteDataset)):
            result = pipeline(source=args.source, format=args.format, categories=args.categories,
                              per_class=args.per_class, data_root=str(catalog.data_root), latents=args.latent,
                              recipes=args.recipe, epochs=args.epochs, overrides=_build_overrides(args))
    except BuildFailed as exc:
        if report_path.exists():
            _print_summary(report_path, {})
        print(f"flow: {exc}; nothing was trained (the published dataset and the registry are unchanged)",
              file=sys.stderr)
        return 1
    from flows.cli_evaluate import print_evaluation

    _print_summary(report_path, result["build"].get("task_states", {}))
    print_training(result["train"])
    print_evaluation(result["evaluate"])
    from flows.cli_generate import print_study

    if result["feasibility"] is not None:
        print_study(result["feasibility"])
    return 0


def _registry_check(args: argparse.Namespace) -> int:
    """``flow registry check``: one line per registered version, its problems; exit 1 if any."""
    from tasks.train import registry_uri
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.model.registry import check_registry

    uri = registry_uri(Catalog.load(args.data_root))
    rows = check_registry(uri)
    bad = [r for r in rows if r["problems"]]
    for r in rows:
        alias = f" @{','.join(r['aliases'])}" if r["aliases"] else ""
        print(f"{'PROBLEM' if r['problems'] else 'ok     '} {r['name']} v{r['version']}{alias} (run {r['run_id']})"
              + "".join(f"\n        {p}" for p in r["problems"]))
    print(f"registry check {uri}: {len(rows)} version(s), "
          + ("all whole" if not bad else f"{len(bad)} with problems"
             + (f", {sum(bool(r['aliases']) for r in bad)} of them behind an alias" if any(r['aliases'] for r in bad) else "")))
    return 1 if bad else 0


def _print_summary(report_path: Path, task_states: dict[str, str]) -> None:
    import json

    from rich.console import Console
    from rich.table import Table

    rep = json.loads(report_path.read_text())
    table = Table(title=f"build-dataset ({rep['format']})")
    cols = ("lines", "accepted", "quarantined", "duplicates", "capped", "blank_lines", "valid", "rejected")
    table.add_column("category")
    table.add_column("status")
    for c in cols:
        table.add_column(c.replace("_", " "), justify="right")
    table.add_column("quarantine / rejection reasons", overflow="fold")
    for cat, row in rep["categories"].items():
        if row["status"] != "ok":
            table.add_row(cat, f"[red]{row['status']}[/red]", *[""] * len(cols), row.get("error", ""))
            continue
        table.add_row(cat, "ok", *[str(row.get(c, "")) for c in cols], _reasons(row))
    tot = rep["totals"]
    table.add_row("total", "", *[str(tot.get(c, "")) for c in cols], _reasons(tot), style="bold")
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    if task_states:
        counts: dict[str, int] = {}
        for s in task_states.values():
            counts[s] = counts.get(s, 0) + 1
        console.print("tasks: " + ", ".join(f"{n} {s.lower()}" for s, n in sorted(counts.items())))
    if "transits" in tot:
        errs = [r["max_tip_error_mm"] for r in rep["categories"].values() if "max_tip_error_mm" in r]
        console.print(f"transits: {tot['transits']} ({tot['transits_ompl']} by OMPL); "
                      f"max pen-down tip error {max(errs, default=0):.3f} mm")
    failed = sorted(c for c, row in rep["categories"].items() if row["status"] != "ok")
    ok = len(rep["categories"]) - len(failed)
    if failed:
        console.print(f"[red]{len(failed)} of {len(rep['categories'])} categories failed[/red] ({', '.join(failed)}); "
                      f"the counts of the {ok} that ran {'reconcile' if rep['reconciles'] else 'DO NOT reconcile'}")
    else:
        console.print(f"counts reconcile: {rep['reconciles']}")
    dataset = rep.get("dataset") or {}
    if dataset.get("published"):
        console.print(f"dataset {dataset['dataset_version']}: {dataset['n_trajectories']} trajectories in "
                      f"{dataset['n_shards']} shards ({dataset['manifest']})")
    elif dataset:
        previous = dataset.get("previous_version")
        console.print(f"[red]dataset not published[/red]: {dataset.get('reason') or dataset.get('error')}"
                      + (f" (still version {previous})" if previous else " (no dataset published yet)"))
    console.print(f"report: {report_path}")


def _reasons(row: dict[str, Any]) -> str:
    both = {**row.get("quarantine_reasons", {}), **{f"rejected:{k}": v for k, v in row.get("rejection_reasons", {}).items()}}
    return ", ".join(f"{k} {v}" for k, v in both.items())


if __name__ == "__main__":
    sys.exit(main())
