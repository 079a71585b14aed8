"""Flow ``pipeline``: the main job, the whole chain on one data root.

1. ``build-dataset`` (a nested flow: download, ingest, trajectories, shards, report);
2. ``train`` the CVAE at the requested latent sizes (default all four) on the dataset just
   published, promoting by the registry's rule;
3. ``evaluate`` the champions of those families (ISO 9283, the paper's Table 2) into the
   Parquet tables and figures.
A failed build stops the chain before training: the published dataset and the registry stay as
they were.

``epochs`` defaults to ``MAIN_JOB_EPOCHS``: on the embedded default the four models stop early
at 36-61 epochs when allowed 200 (10 min of training on 2 cores). With 40 the whole job took
7 min 38 s on a quiet machine and 11 min on a busier one; 30 keeps it under 10 min. Pass
``epochs`` (CLI ``--epochs``) for more on bigger data.
"""

from __future__ import annotations

from typing import Any

from prefect import flow

from flows.build_dataset import build_dataset
from flows.evaluate import evaluate
from flows.train import check_train_args, train
from trajectory_lib.core.catalog import Catalog

MAIN_JOB_EPOCHS = 30


@flow(name="pipeline")
def pipeline(source: str | None = None, format: str | None = None, categories: list[str] | None = None,
             per_class: int | None = None, data_root: str | None = None, latents: list[int] | None = None,
             losses: list[str] | None = None, epochs: int | None = None,
             overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    epochs = MAIN_JOB_EPOCHS if epochs is None else epochs
    check_train_args(latents, losses, epochs, catalog.train_defaults)  # fail before hours of building
    built = build_dataset(source=source, format=format, categories=categories, per_class=per_class,
                          data_root=str(catalog.data_root), overrides=overrides)
    fmt = format or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    trained = train(latents=latents, losses=losses, epochs=epochs, format=fmt, data_root=str(catalog.data_root))
    lat, kinds = check_train_args(latents, losses, epochs, catalog.train_defaults)
    scored = evaluate(latents=lat, losses=kinds, format=fmt, data_root=str(catalog.data_root))
    return {"build": built, "train": trained, "evaluate": scored}
