"""``flow run train | retrain | pipeline``: the training side of the command line.

Usage::

    flow run train    [--latent 16,32,64,128] [--recipe fit|paper|task-space|pca[,...]] [--epochs N] [--data-root DIR]
    flow run retrain  [--latent ...] [--recipe ...] [--epochs N] [--data-root DIR]
    flow run pipeline [build-dataset options] [--latent ...] [--recipe ...] [--epochs N]

``train`` trains on the published dataset and registers every model in MLflow (SQLite under the
data root, or ``$MLFLOW_TRACKING_URI``); ``retrain`` trains only the families whose champion is
older than the dataset; ``pipeline`` is the main job: build the dataset, then train.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def _ints(value: str) -> list[int]:
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r}: comma-separated integers expected") from None


def _names(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def add_train_options(p: argparse.ArgumentParser, with_data_root: bool = True) -> None:
    p.add_argument("--latent", type=_ints, help="latent sizes (default 16,32,64,128)")
    p.add_argument("--recipe", "--loss", dest="recipe", type=_names,
                   help="training recipes, comma-separated: fit | paper | task-space | pca (the linear baseline) | "
                        "one of the catalog's train.recipes (default: the catalog's train.recipe, and pca)")
    p.add_argument("--epochs", type=int, help="at most this many epochs (early stopping may end sooner)")
    if with_data_root:
        from flows.cli_common import add_data_root

        add_data_root(p)
        p.add_argument("--format", choices=("simplified", "raw"), help="dataset format (default: the catalog's)")


def check_train_cli(args: argparse.Namespace) -> str | None:
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.core.config import ConfigError
    from flows.train import check_train_args

    for flag, value in (("--latent", args.latent), ("--recipe", args.recipe)):
        if value is not None and not value:
            return f"{flag}: an empty list (leave the option out for the default)"
    try:
        check_train_args(args.latent, args.recipe, args.epochs, Catalog.load(args.data_root).train_defaults)
    except ConfigError as exc:
        return str(exc)
    return None


def run_train(args: argparse.Namespace, which: str) -> int:
    problem = check_train_cli(args)
    if problem:
        print(f"flow: {problem}", file=sys.stderr)
        return 2
    from flows.local_api import run_cli_flow
    from flows.train import NoDataset, retrain, train
    from trajectory_lib.model.checkpoint import NotSafetensors
    from trajectory_lib.model.training import Diverged

    fn = train if which == "train" else retrain
    result, status = run_cli_flow(lambda: fn(latents=args.latent, recipes=args.recipe, epochs=args.epochs,
                                             format=args.format, data_root=args.data_root),
                                  (NoDataset, Diverged, NotSafetensors))
    if status:
        return status
    print_training(result)
    return 0


def print_training(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(width=None if sys.stdout.isatty() else 160)
    for u in result.get("unchanged", []):
        console.print(f"{u['name']}: nothing to do, champion v{u['champion_version']} was trained on the published "
                      f"dataset {u['dataset_version']}")
    if not result["models"]:
        if "unchanged" in result:
            console.print(f"retrain: dataset {result['dataset_version']} unchanged; nothing trained")
        return
    table = Table(title=f"Models trained on dataset {result['dataset_version']}")
    for col in ("model", "version", "epochs", "best epoch", "val loss", "samples/s", "champion", "decision"):
        table.add_column(col, justify="left" if col in ("model", "decision") else "right", overflow="fold")
    for m in result["models"]:
        table.add_row(m["name"], str(m["version"]), f"{m['epochs_run']}{' (early stop)' if m['stopped_early'] else ''}",
                      str(m["best_epoch"]), f"{m['best_val_loss']:.3f}" if m["best_val_loss"] == m["best_val_loss"] else "-",
                      f"{m['samples_per_s']:.0f}" if m["samples_per_s"] else "-",
                      "yes" if m["promote"] or m.get("reason") == "already the champion" else "no", m["reason"])
    console.print(table)
    console.print(f"registry: {result['registry']}  (load with models:/<model>@champion)")
