"""``flow dataset info | verify | gc``: the published dataset versions (dataset/versions.py).

Usage::

    flow dataset info   [--format simplified|raw] [--data-root DIR]
    flow dataset verify [--version V] [--format ...] [--data-root DIR]
    flow dataset gc     [--dry-run] [--format ...] [--data-root DIR]

``gc`` removes the versions that are not current, that no registered model or model folder
was trained on and that no reader (a training, an evaluation) holds, then the shard files no
remaining version names.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from flows.cli_common import add_data_root, subcommand

if TYPE_CHECKING:
    from trajectory_lib.core.catalog import Catalog


def add_dataset_parsers(sub: argparse._SubParsersAction) -> None:
    ds = sub.add_parser("dataset", help="inspect, verify and clean the published HDF5 dataset versions"
                        ).add_subparsers(dest="dataset_cmd", required=True)
    for name, text, example in (
            ("info", "counts of the current version, per-class table, every published version",
             "flow dataset info --format simplified"),
            ("verify", "checksums, shapes, ranges and splits of a version (default: the current one)",
             "flow dataset verify --version 3f2a"),
            ("gc", "remove old versions no model was trained on and no reader holds",
             "flow dataset gc --dry-run")):
        d = subcommand(ds, name, text, example)
        add_data_root(d)
        d.add_argument("--format", choices=("simplified", "raw"), default="simplified")
        if name == "verify":
            d.add_argument("--version", help="a published dataset version (a prefix is enough)")
        if name == "gc":
            d.add_argument("--dry-run", action="store_true", help="say what would be removed; remove nothing")


def run_dataset(args: argparse.Namespace) -> int:
    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.dataset import versions

    catalog = Catalog.load(args.data_root)
    pointer = catalog.path("shard_manifest", format=args.format)
    if not pointer.exists():
        print(f"flow: no dataset manifest at {pointer} (run `flow run build-dataset` first)", file=sys.stderr)
        return 1
    if args.dataset_cmd == "verify":
        try:
            manifest = versions.resolve(pointer.parent, args.version)
        except versions.DatasetVersionGone as exc:
            print(f"flow: {exc}", file=sys.stderr)
            return 1
        return _verify(manifest)
    if args.dataset_cmd == "gc":
        return _gc(catalog, pointer.parent, args.dry_run)
    return _info(catalog, pointer)


def _verify(manifest: Path) -> int:
    from trajectory_lib.dataset.shards import stray_files, verify

    problems = verify(manifest)
    for p in problems:
        print(f"PROBLEM {p}")
    strays = stray_files(manifest)
    if strays:
        print(f"note: {len(strays)} shard file(s) no version names, left by an interrupted rewrite "
              f"(the dataset is whole; `flow dataset gc` removes them): {', '.join(p.name for p in strays[:3])}")
    print(f"verify {manifest}: {'OK' if not problems else f'{len(problems)} problem(s)'}")
    return 1 if problems else 0


def versions_in_use(catalog: Catalog) -> set[str]:
    """Versions a model was trained on: registered versions' tags and model folders on disk."""
    from trajectory_lib.model.registry import dataset_versions_in_use, tracking_uri

    models = catalog.path("model_registry").parent
    on_disk = {p.name for p in models.iterdir() if p.is_dir() and any(p.glob("cvae_*"))} if models.is_dir() else set()
    return on_disk | dataset_versions_in_use(tracking_uri(catalog.path("model_registry")))


def _gc(catalog: Catalog, folder: Path, dry_run: bool) -> int:
    from trajectory_lib.dataset import versions

    report = versions.collect_garbage(folder, keep=versions_in_use(catalog), dry_run=dry_run)
    verb = "would remove" if dry_run else "removed"
    for v in report.removed:
        print(f"{verb} version {v}")
    for v, why in report.kept.items():
        print(f"kept    version {v} ({why})")
    print(f"gc {folder}: {verb} {len(report.removed)} version(s) and {len(report.files_removed)} file(s), "
          f"{report.bytes_freed / 2**20:.1f} MiB; kept {len(report.kept)}")
    return 0


def _info(catalog: Catalog, pointer: Path) -> int:
    from rich.console import Console
    from rich.table import Table

    from trajectory_lib.dataset import versions
    from trajectory_lib.dataset.shards import iter_info

    m = json.loads(pointer.read_text())
    console = Console(width=None if sys.stdout.isatty() else 120)
    table = Table(title=f"dataset {m['dataset_version']} ({m['n_trajectories']} trajectories, {m['n_shards']} shards, "
                        f"{m['bytes_per_trajectory'] / 1024:.1f} KiB each)")
    for col in ("label", "task", "train", "val", "test", "total"):
        table.add_column(col, justify="left" if col == "task" else "right")
    for i, (t, a, b, c) in enumerate(iter_info(m)):
        table.add_row(str(i), t, str(a), str(b), str(c), str(a + b + c))
    console.print(table)
    in_use = versions_in_use(catalog)
    vt = Table(title="published versions (oldest first)")
    for col in ("version", "published (UTC)", "trajectories", "MiB", "current", "models", "read now"):
        vt.add_column(col, justify="left" if col in ("version", "published (UTC)") else "right")
    for v in versions.list_versions(pointer.parent):
        vt.add_row(v.version, time.strftime("%Y-%m-%d %H:%M", time.gmtime(v.published)), str(v.n_trajectories),
                   f"{v.bytes / 2**20:.1f}", "yes" if v.current else "", "yes" if v.version in in_use else "",
                   "yes" if v.pinned else "")
    console.print(vt)
    console.print(f"manifest: {pointer}")
    return 0
