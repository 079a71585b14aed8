"""``flow run generate`` and ``flow export ros``: drawings for a robot, as ROS 2 bags.

Usage::

    flow run generate --task NAME [--n 16] [--latent 64 | --model-uri URI] [--recipe fit|paper|task-space]
                      [--from-test K | --prior [parzen|model|diffusion]] [--seed S] [--out DIR] [--data-root DIR]
    flow run generate --all-tasks [--n 8] [--sources test,prior,parzen] [--compliance 2,8] [--latent 64 | --model-uri URI]
    flow export ros [--split test] [--limit N] [--out DIR] [--data-root DIR]

``generate`` decodes n drawings of a task (from a prior, by default the catalog's
``generate.prior``: the Parzen window on the model's train codes; or from the posterior of the
task's first K test drawings), checks each in pybullet (simulation/feasibility.py), time-parameterises
the feasible ones under the Panda's limits (export/timing.py) and writes an MCAP bag with one
``trajectory_msgs/JointTrajectory`` each, the URDF, a JSON sidecar, a table and a figure; it
prints the feasibility rate as decoded and after repair (generation/repair.py), and the rejection
reasons. ``--all-tasks`` runs the feasibility study instead (generation/study.py): n drawings of
every task from each source, as decoded and repaired, at each pen compliance; a table of rates
per task, a grid figure per source and one bag of the feasible drawings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_generate_parsers(run: argparse._SubParsersAction, sub: argparse._SubParsersAction) -> None:
    from flows.cli_common import add_data_root, subcommand

    g = subcommand(run, "generate", "generate drawings, check feasibility, time them, write a ROS 2 bag",
                   "flow run generate --task apple --n 16 --latent 64   (or: --all-tasks for the feasibility study)",
                   registry=True)
    what = g.add_mutually_exclusive_group(required=True)
    what.add_argument("--task", help="the category to draw (one of the dataset's tasks)")
    what.add_argument("--all-tasks", action="store_true",
                      help="the feasibility study: every task, test posteriors and prior, repair off and on")
    g.add_argument("--n", type=int, help="how many drawings (default 16; per task and source with --all-tasks: 8)")
    g.add_argument("--sources", type=_names, help="with --all-tasks: some of test,prior,aggregate,parzen,diffusion (default test,prior,parzen)")
    g.add_argument("--compliance", type=_numbers, metavar="MM,MM",
                   help="with --all-tasks: pen compliances in mm (default: the catalog's, 2, and 8)")
    g.add_argument("--quality-n", type=int, metavar="N",
                   help="with --all-tasks: drawings per task and source of the generation-quality table "
                        "(default 64; 0: no table)")
    which = g.add_mutually_exclusive_group()
    which.add_argument("--latent", type=int, help="use cvae-latent<k>@champion (default 64)")
    which.add_argument("--model-uri", help="models:/name@alias, models:/name/N or runs:/ID")
    g.add_argument("--recipe", "--loss", dest="recipe", help="model family's recipe (default: the catalog's train.recipe)")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--from-test", type=int, metavar="K", help="from the posterior of the task's first K test drawings")
    src.add_argument("--prior", nargs="?", const="", default=None, metavar="KIND",
                     help="from a prior (the default): parzen (the catalog's generate.prior: a Parzen window on the "
                          "model's train codes, which draws its task), model (the recipe's own p(z | y): the learned "
                          "per-task Gaussian of fit, N(0, I) for the paper's) or diffusion")
    g.add_argument("--seed", type=int, help="random seed (default 0)")
    g.add_argument("--out", help="output folder (default: the catalog's generation_run)")
    add_data_root(g)
    g.add_argument("--format", choices=("simplified", "raw"), help="dataset format (default: the catalog's)")
    ex = sub.add_parser("export", help="export dataset trajectories").add_subparsers(dest="export_cmd", required=True)
    r = subcommand(ex, "ros", "a dataset split as a ROS 2 bag of JointTrajectory messages",
                   "flow export ros --split test --limit 100")
    r.add_argument("--split", choices=("train", "val", "test"), default="test")
    r.add_argument("--limit", type=int, help="at most this many trajectories")
    r.add_argument("--out", help="output folder (default: the catalog's ros_export)")
    add_data_root(r)
    r.add_argument("--format", choices=("simplified", "raw"), help="dataset format (default: the catalog's)")


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _numbers(text: str) -> list[float]:
    try:
        return [float(t) for t in _names(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give numbers separated by commas, e.g. 2,8") from None


def run_generate(args: argparse.Namespace) -> int:
    from flows.generate import check_generate_args
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.core.config import ConfigError

    if args.all_tasks:
        return run_study(args)
    if args.sources or args.compliance:
        print("flow: --sources and --compliance go with --all-tasks", file=sys.stderr)
        return 2

    try:
        check_generate_args(args.task, args.n, args.latent, args.recipe, args.from_test, args.seed,
                            Catalog.load(args.data_root), args.prior or None)
    except ConfigError as exc:
        print(f"flow: {exc}", file=sys.stderr)
        return 2
    from flows.generate import generate
    from flows.local_api import run_cli_flow
    from flows.train import NoDataset
    from trajectory_lib.model.registry import ModelFilesMissing

    # ValueError: an unknown task, another task list
    result, status = run_cli_flow(
        lambda: generate(task=args.task, n=args.n, latent=args.latent, recipe=args.recipe, model_uri=args.model_uri,
                         from_test=args.from_test, seed=args.seed, out=args.out, format=args.format,
                         data_root=args.data_root, prior=args.prior or None),
        (NoDataset, ValueError, ModelFilesMissing), missing_hint="; train it first (`flow run train`)")
    if status:
        return status
    s = result["summary"]
    for row in result["summaries"]:
        print(f"{row['model']} v{row['model_version']}: {row['task']} ({row['source']}, seed {row['seed']}, "
              f"{'after repair' if row['repair'] else 'as decoded'}): {row['feasible']} of {row['n']} feasible "
              f"({100 * row['feasibility_rate']:.0f}%)" + (f"; rejected: {row['reasons']}" if row["feasible"] < row["n"] else ""))
    if s["median_duration_s"] is not None:
        print(f"median duration at the Panda's limits: {s['median_duration_s']:.2f} s")
    print(f"bag: {result['bag']}\nsidecar: {result['sidecar']}\ntable: {result['table']} "
          f"(summary: {result['summary_table']})\nfigure: {result['figure']}")
    _print_animations(result.get("animations", []))
    return 0


def _print_animations(paths: list[str]) -> None:
    if paths:
        print(f"animation{'s' if len(paths) > 1 else ''} of the robot drawing: {paths[0]}"
              + (f" (+{len(paths) - 1} more in {Path(paths[0]).parent})" if len(paths) > 1 else ""))


def run_study(args: argparse.Namespace) -> int:
    from flows.generate import check_study_args, feasibility, model_settings
    from flows.local_api import run_cli_flow
    from flows.train import NoDataset
    from trajectory_lib.model.registry import ModelFilesMissing
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.core.config import ConfigError

    if args.from_test or args.prior is not None:
        print("flow: with --all-tasks give --sources test,prior,parzen (test: the posteriors of n test drawings per task)",
              file=sys.stderr)
        return 2
    try:
        model_settings(None, args.latent, args.recipe, args.seed, Catalog.load(args.data_root))
        check_study_args(args.n, args.sources, args.compliance, args.quality_n)
    except ConfigError as exc:
        print(f"flow: {exc}", file=sys.stderr)
        return 2
    result, status = run_cli_flow(
        lambda: feasibility(n=args.n, latent=args.latent, recipe=args.recipe, model_uri=args.model_uri,
                            sources=args.sources, compliance=args.compliance, seed=args.seed, out=args.out,
                            format=args.format, data_root=args.data_root, quality_n=args.quality_n),
        (NoDataset, ValueError, ModelFilesMissing), missing_hint="; train it first (`flow run train`)")
    if status:
        return status
    print_study(result)
    return 0


def print_study(result: dict) -> None:
    """The study's rates per task and source (as decoded / repaired, per compliance) and its files."""
    from rich.console import Console
    from rich.table import Table

    from trajectory_lib.generation.study import rate_table

    m = result["model"]
    wide = rate_table(result["rows"], result.get("quality"))
    table = Table(title=f"feasibility of {m['model']} v{m.get('model_version')} ({m['recipe']}): rate per task",
                  caption="decoded / repaired: as the model decodes it / after repair, at a pen compliance of N mm; "
                          "median s: TOPP-RA duration; repair mm: repair's median pen-tip move (median over drawings); "
                          "recognised: by the dataset's recogniser, of the source's generation-quality drawings")
    for col in wide.columns:
        table.add_column(str(col), justify="left" if col in ("source", "task") else "right")
    for _, row in wide.iterrows():
        table.add_row(*[f"{v:.0%}" if isinstance(v, float) and c not in ("median s", "repair mm") else
                        (f"{v:.1f}" if isinstance(v, float) and v == v else str(v)) for c, v in row.items()])
    console = Console(width=None if sys.stdout.isatty() else 160)
    console.print(table)
    console.print(f"{result['n_exported']} feasible drawings in the bag: {result['bag']}\n"
                  f"figures: {', '.join(result['figures'].values())}\nsidecar: {result['sidecar']}")
    _print_animations(result.get("animations", []))
    if result.get("quality"):
        print_quality(result, console)


def print_quality(result: dict, console) -> None:
    """The generation-quality table, one line per source (all tasks), and where the rest is."""
    from rich.table import Table

    from trajectory_lib.evaluation.generation_quality import MEMORISATION_RATIO, summary

    m = result["model"]
    rows = result["quality"]
    df = summary(rows)
    acc = rows[0]["recogniser_val_accuracy"]
    table = Table(title=f"generation quality of {m['model']} v{m.get('model_version')}: what each source draws",
                  caption=f"recognised: by the dataset's recogniser ({acc:.0%} on real val drawings; chance "
                          f"{1 / len({r['task'] for r in rows if r['task'] != 'all'}):.0%}), worst: its worst task; "
                          "diversity: within-task raster distance / real test's; Fréchet: in the recogniser's "
                          f"features, vs real test; memorisation: nearest-train distance / real test's (< "
                          f"{MEMORISATION_RATIO:g}: copies its training data); feasible: after repair")
    for col in ("source", "n", "recognised", "worst", "diversity", "Fréchet", "memorisation", "feasible"):
        table.add_column(col, justify="left" if col == "source" else "right")
    for _, r in df.iterrows():
        table.add_row(r.source, str(int(r.n)), f"{r.recognised:.0%}", f"{r['worst task']:.0%}", f"{r.diversity:.2f}",
                      f"{r.frechet:.0f}", f"{r.memorisation_ratio:.2f}", f"{r.feasible_after_repair:.0%}")
    console.print(table)
    console.print(f"per task: {result['quality_table']}; figure: {result['figures'].get('samples')}")


def run_export(args: argparse.Namespace) -> int:
    from flows.generate import export_ros_flow
    from flows.local_api import run_cli_flow
    from flows.train import NoDataset

    if args.limit is not None and args.limit < 1:
        print("flow: --limit must be >= 1", file=sys.stderr)
        return 2
    result, status = run_cli_flow(lambda: export_ros_flow(split=args.split, limit=args.limit, out=args.out,
                                                          format=args.format, data_root=args.data_root), (NoDataset,))
    if status:
        return status
    print(f"{result['n']} {args.split} trajectories of dataset {result['dataset_version']}: {result['bag']} "
          f"(sidecar {result['sidecar']})")
    return 0
