"""Flow ``pipeline``: the main job, the whole chain on one data root.

1. ``build-dataset`` (a nested flow: download, ingest, trajectories, shards, report);
2. ``train`` the CVAE at the requested latent sizes (default all four) on the dataset just
   published, promoting by the registry's rule;
3. ``evaluate`` the champions of those families (ISO 9283, the paper's Table 2) into the
   Parquet tables and figures;
4. a small ``feasibility`` study of the champion Model 64 of the catalog's recipe (or the first
   latent trained): ``MAIN_JOB_STUDY_N`` drawings per task from test posteriors and new ones from
   the model's prior p(z | y) (`fit` learns it per task), as decoded and repaired, at the catalog's pen compliance and
   at 8 mm; the feasible test ones as a ROS 2 bag.
A failed build stops the chain before training: the published dataset and the registry stay as
they were.

The main job builds the embedded default with 3 augmented copies of every drawing
(``MAIN_JOB_AUGMENT``; ``--augment 0`` for none), the pen's descent and rise in steps
(``MAIN_JOB_VERTICAL_FLOOR``; ``--vertical-floor``), and trains Model 64 (``MAIN_JOB_LATENTS``) with
the catalog's recipe (``fit``: a step budget, ~4.5 min on 2 cores) and the pca baseline of the
same size, so that README command 1 stays within minutes; ``latents`` (CLI ``--latent 16,32,64,128``) gives the
whole Table 2, ``recipes`` (``--recipe fit,paper``) other recipes, ``epochs`` caps the epochs.
"""

from __future__ import annotations

from typing import Any

from prefect import flow

from flows.build_dataset import build_dataset
from flows.evaluate import evaluate
from flows.generate import feasibility
from flows.train import check_train_args, train
from trajectory_lib.core.catalog import Catalog

MAIN_JOB_LATENTS = [64]
# the main job's dataset: every drawing and 3 augmented copies (docs/experiments.md: test path
# accuracy 3.73 cm against 3.94 without, at the same step budget); a build of its own
# (`flow run build-dataset`) takes the catalog's run.ingest.augment (0) unless --augment says
MAIN_JOB_AUGMENT = 3
# and the pen's descent and rise in steps by length down to 6 mm over the paper rather than one
# 30 mm step (docs/dataset.md): test path accuracy 0.12-0.13 cm better at the same step budget, on
# two CPU types, and the same Parzen prior drawings (docs/experiments.md points 19 and 23);
# `--vertical-floor` overrides it, a build of its own takes the catalog's (null: one step)
MAIN_JOB_VERTICAL_FLOOR = 0.006
MAIN_JOB_STUDY_N = 8  # drawings per task of the closing feasibility study
# reconstructions of test drawings; new drawings from the model's own prior p(z | y) and from the Parzen
# prior on its train codes (model/latent_prior.py), which draws its task (docs/experiments.md point 18)
MAIN_JOB_STUDY_SOURCES = ("test", "prior", "parzen")


def main_job_overrides(overrides: dict[str, dict[str, Any]] | None) -> dict[str, dict[str, Any]]:
    """The build's run-config overrides: the main job's augmentation and pen descent unless given."""
    given = {section: {k: v for k, v in ((overrides or {}).get(section) or {}).items() if v is not None}
             for section in ("ingest", "planning")}
    return {**(overrides or {}), "ingest": {"augment": MAIN_JOB_AUGMENT, **given["ingest"]},
            "planning": {"vertical_floor": MAIN_JOB_VERTICAL_FLOOR, **given["planning"]}}


@flow(name="pipeline")
def pipeline(source: str | None = None, format: str | None = None, categories: list[str] | None = None,
             per_class: int | None = None, data_root: str | None = None, latents: list[int] | None = None,
             recipes: list[str] | None = None, epochs: int | None = None,
             overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    latents = latents or MAIN_JOB_LATENTS
    overrides = main_job_overrides(overrides)
    check_train_args(latents, recipes, epochs, catalog.train_defaults)  # fail before hours of building
    built = build_dataset(source=source, format=format, categories=categories, per_class=per_class,
                          data_root=str(catalog.data_root), overrides=overrides)
    fmt = format or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    trained = train(latents=latents, recipes=recipes, epochs=epochs, format=fmt, data_root=str(catalog.data_root))
    lat, names = check_train_args(latents, recipes, epochs, catalog.train_defaults)
    scored = evaluate(latents=lat, recipes=names, format=fmt, data_root=str(catalog.data_root))
    from trajectory_lib.model.config import default_recipe
    from trajectory_lib.model.registry import PCA

    cvae = [r for r in names if r != PCA]  # the study is of a generative model: none if only pca was trained
    recipe = default_recipe(catalog.train_defaults)
    studied = feasibility(n=MAIN_JOB_STUDY_N, latent=64 if 64 in lat else lat[0],
                          recipe=recipe if recipe in cvae else cvae[0], sources=list(MAIN_JOB_STUDY_SOURCES), format=fmt,
                          data_root=str(catalog.data_root)) if cvae else None
    return {"build": built, "train": trained, "evaluate": scored, "feasibility": studied}
