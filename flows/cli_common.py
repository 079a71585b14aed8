"""Pieces every ``flow`` subcommand shares: the ``--data-root`` option and the help epilog
(one example and the defaults the command will use, resolved from the catalog)."""

from __future__ import annotations

import argparse
import os

DATA_ROOT_HELP = "data root (default: $TRAJECTORY_DATA_ROOT, else the catalog's data_root: %s)"


def _default_root() -> str:
    try:
        from trajectory_lib.core.catalog import Catalog

        return str(Catalog.load(None).data_root)
    except Exception:  # a broken catalog is reported by `flow` itself, with exit 2
        return "./data"


def add_data_root(p: argparse.ArgumentParser, help: str | None = None) -> None:
    p.add_argument("--data-root", help=help or DATA_ROOT_HELP % _default_root())


def epilog(example: str, *, registry: bool = False, latents: bool = False) -> str:
    """``example: ...`` and ``defaults: ...`` lines for a subcommand's --help."""
    root = _default_root()
    parts = [f"data root {root}"]
    if registry:
        env = os.environ.get("MLFLOW_TRACKING_URI")
        parts.append(f"registry {env} ($MLFLOW_TRACKING_URI)" if env else
                     f"registry sqlite:///{root}/06_models/mlflow.db (or $MLFLOW_TRACKING_URI)")
    if latents:
        parts.append("latent sizes 16,32,64,128, the catalog's train.recipe and the pca baseline")
    return f"example:\n  {example}\n\ndefaults: " + "; ".join(parts)


def subcommand(parent: argparse._SubParsersAction, name: str, help: str, example: str, **defaults: bool
               ) -> argparse.ArgumentParser:
    """A subparser whose --help ends with an example and the defaults it will use."""
    return parent.add_parser(name, help=help, description=help, epilog=epilog(example, **defaults),
                             formatter_class=argparse.RawDescriptionHelpFormatter)
