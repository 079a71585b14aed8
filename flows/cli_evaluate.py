"""``flow run evaluate``: the ISO 9283 evaluation from the command line.

Usage::

    flow run evaluate [--models 16,32,64,128 | --model-uri URI] [--recipe fit,paper,task-space,pca]
                      [--split test] [--data-root DIR] [--format simplified|raw] [--dump-samples PATH]

Scores the champion of each requested family (default: every latent size and recipe, the pca
baseline included; a family never trained is skipped and named) or the one ``--model-uri`` (``models:/name@alias``,
``models:/name/3``, ``runs:/<run id>``), writes the Parquet tables and figures, and prints Table 2
in the paper's layout with the paper's values beside ours.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_evaluate_options(p: argparse.ArgumentParser, with_data_root: bool = True) -> None:
    from flows.cli_train import _ints, _names

    p.add_argument("--models", type=_ints, help="latent sizes whose champions to score (default 16,32,64,128)")
    p.add_argument("--model-uri", help="score this one model instead (models:/name@alias, models:/name/N, runs:/ID)")
    p.add_argument("--split", choices=("train", "val", "test"), help="command paths from this split (default test)")
    p.add_argument("--dump-samples", help="write every commanded and generated trajectory to this HDF5 file")
    if with_data_root:
        p.add_argument("--recipe", "--loss", dest="recipe", type=_names,
                       help="recipes whose champions to score, comma-separated (default: every recipe and pca)")
        from flows.cli_common import add_data_root

        add_data_root(p)
        p.add_argument("--format", choices=("simplified", "raw"), help="dataset format (default: the catalog's)")


def check_evaluate_cli(args: argparse.Namespace, recipes: list[str] | None) -> str | None:
    from flows.evaluate import check_evaluate_args
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.core.config import ConfigError

    if args.models is not None and not args.models:
        return "--models: an empty list (leave the option out for the default)"
    if args.models and args.model_uri:
        return "--models and --model-uri: give one or the other"
    from trajectory_lib.core.catalog import CatalogError

    try:
        catalog = Catalog.load(args.data_root)
        check_evaluate_args(args.models, recipes, args.split, catalog.evaluate_defaults, catalog.train_defaults)
    except (ConfigError, CatalogError) as exc:
        return str(exc.args[0]) if exc.args else str(exc)
    return None


def run_evaluate(args: argparse.Namespace) -> int:
    problem = check_evaluate_cli(args, args.recipe)
    if problem:
        print(f"flow: {problem}", file=sys.stderr)
        return 2
    from flows.evaluate import NoModels, evaluate
    from trajectory_lib.model.registry import ModelFilesMissing
    from flows.local_api import run_cli_flow
    from flows.train import NoDataset

    # ValueError: a malformed URI, another task list; the registry: no such model, version or alias
    result, status = run_cli_flow(
        lambda: evaluate(latents=args.models, recipes=args.recipe, model_uri=args.model_uri, split=args.split,
                         format=args.format, data_root=args.data_root, dump_samples=args.dump_samples),
        (NoDataset, NoModels, ValueError, ModelFilesMissing), missing_hint="")
    if status:
        return status
    print_evaluation(result)
    return 0


def print_evaluation(result: dict[str, Any]) -> None:
    import pandas as pd
    from rich.console import Console

    from trajectory_lib.evaluation import table2

    console = Console(width=None if sys.stdout.isatty() else 200)
    t2 = pd.read_parquet(result["tables"]["table2"])
    split = result["settings"]["split"]
    for recipe in sorted(set(t2.recipe), key=lambda r: (r == "pca", r != "paper", r)):
        if not set(t2[t2.recipe == recipe].latent) & set(table2.LATENTS):
            continue  # task-mean: no latent, a row of the families' table
        console.print(table2.render(t2, recipe=recipe, split=split))
        compare = result["settings"].get("compare_split")
        if compare and compare in set(t2.split):
            c = t2[(t2.recipe == recipe) & (t2.condition == "clean")]
            line = ", ".join(f"Model {k}: {c[(c.latent == k) & (c.split == compare)].path_accuracy_cm_mean.mean():.2f} "
                             f"({compare}) vs {c[(c.latent == k) & (c.split == split)].path_accuracy_cm_mean.mean():.2f} "
                             f"({split})" for k in sorted(set(c.latent)))
            console.print(f"path accuracy on {compare} vs {split} command paths, cm: {line}")
    console.print(table2.recipe_summary(t2, split, result["settings"].get("compare_split")))
    if "noise_sweep" in result["tables"]:
        sweep = pd.read_parquet(result["tables"]["noise_sweep"])
        if len(sweep):
            console.print(table2.noise_sweep_table(sweep))
    budget = ", ".join(f"{m['model']} v{m['model_version']}: {_budget(m)}" for m in result["models"]
                       if "inference" not in m)
    console.print(f"training budget: {budget}")
    refined = sorted({m["inference"] for m in result["models"] if str(m.get("recipe", "")).endswith("+refined")})
    if refined:
        console.print(f"+refined families: the same models, posterior means {', '.join(refined)} on each command's "
                      "own training loss (semi-amortized inference, trajectory_lib/model/inference.py)")
    console.print(table2.data_note(result["tasks"], result["train_per_task"], result["dataset_version"]))
    if result["missing"]:
        console.print(f"not evaluated (no champion): {', '.join(result['missing'])}")
    console.print(f"tables: {', '.join(sorted(result['tables']))} in {_folder(result['tables'])}")
    console.print(f"figures: {len(result['figures'])} in {_folder(result['figures'])}")
    if result.get("dump"):
        console.print(f"samples: {result['dump']}")


def _budget(m: dict[str, Any]) -> str:
    """How long a model trained: steps for a step budget, epochs otherwise; pca: closed form."""
    if m.get("recipe") == "pca":
        return "fitted in closed form"
    stop = ", early stop" if m["stopped_early"] else ""
    if m.get("step_budget"):
        return f"best at step {m['best_step']} (epoch {m['best_epoch']}) of {m['step_budget']} steps allowed{stop}"
    return f"best epoch {m['best_epoch']} of {m['epochs_run']} run ({m['epoch_budget']} allowed{stop})"


def _folder(paths: dict[str, str]) -> str:
    from pathlib import Path

    return str(Path(next(iter(paths.values()))).parent)
