"""Flows ``train`` and ``retrain``: the CVAE at the paper's latent sizes, kept in an MLflow registry.

``train`` (steps):
1. find the published dataset (the shard manifest) and check it;
2. train each requested latent size x loss (cached: a rerun on the same dataset and settings
   trains nothing; an interrupted training resumes from its last epoch checkpoint);
3. register each training as a new version of ``cvae-latent{k}`` (``-task-space`` for the
   other loss) and move the ``champion`` alias by the promotion rule (promotion.py).

``retrain`` (scheduled, deploy/prefect.yaml): for each model family whose champion was trained on
another dataset version than the published one, train a challenger and apply the same rule;
with an unchanged dataset it trains nothing and says so. The promotion score is the mean path
accuracy on the validation command paths (model/promotion.py). Decision, both scores and the rule go
to the challenger's MLflow run and to the flow's result.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from flows.build_dataset import settle
from tasks.train import promote, registry_uri, train_cvae
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import ConfigError
from trajectory_lib.dataset.shards import verify
from trajectory_lib.model import promotion
from trajectory_lib.model.config import LATENT_SIZES, LOSS_KINDS, TrainSection
from trajectory_lib.model.registry import model_name


class NoDataset(RuntimeError):
    """No published dataset to train on."""


def check_train_args(latents: list[int] | None, losses: list[str] | None, epochs: int | None,
                     train_section: dict[str, Any]) -> tuple[list[int], list[str]]:
    """The latent sizes and losses to train; ConfigError (one line) on a bad value."""
    lat = list(latents or LATENT_SIZES)
    bad = [k for k in lat if k not in LATENT_SIZES]
    if bad or len(set(lat)) != len(lat):
        raise ConfigError(f"latent sizes {lat}: each must be one of {list(LATENT_SIZES)}, without repeats")
    kinds = list(losses or [TrainSection.from_dict(train_section).loss.kind])
    if any(k not in LOSS_KINDS for k in kinds) or len(set(kinds)) != len(kinds):
        raise ConfigError(f"losses {kinds}: each must be one of {list(LOSS_KINDS)}, without repeats")
    if epochs is not None and (not isinstance(epochs, int) or isinstance(epochs, bool) or epochs < 1):
        raise ConfigError(f"epochs = {epochs!r}: must be an integer >= 1")
    return lat, kinds


def published_manifest(catalog: Catalog, fmt: str | None) -> Path:
    """The dataset of ``fmt`` (default: the catalog's run.ingest.format), verified."""
    fmt = fmt or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    manifest = catalog.path("shard_manifest", format=fmt)
    if not manifest.exists():
        raise NoDataset(f"no published dataset at {manifest}: run `flow run build-dataset` first")
    problems = verify(manifest)
    if problems:
        raise NoDataset(f"the dataset at {manifest} fails verification ({problems[0]}; "
                        f"{len(problems)} problem(s)): rebuild it with `flow run build-dataset`")
    return manifest


def _train_and_decide(catalog: Catalog, manifest: Path, latents: list[int], losses: list[str],
                      train_section: dict[str, Any], epochs: int | None) -> list[dict[str, Any]]:
    """Train one challenger per family (one at a time: each uses both cores), then promote by
    the rule. Returns one decision per family."""
    root = str(catalog.data_root)
    uri = registry_uri(catalog)
    decisions = []
    for loss in losses:
        for latent in latents:
            kwargs = dict(manifest_path=str(manifest), latent=latent, loss=loss, train_section=train_section,
                          data_root=root, epochs=epochs)
            trained = settle(train_cvae, kwargs, train_cvae.submit(**kwargs)).result()
            if not promotion.version_is(trained["name"], trained["version"], trained["run_id"], uri):
                # a cache hit naming a version this registry does not hold (the store was reset)
                get_run_logger().info("%s v%d is not in %s: training again", trained["name"], trained["version"], uri)
                trained = train_cvae.with_options(refresh_cache=True).submit(**kwargs).result()
            decision = promotion.decide(trained["name"], trained["version"], manifest, uri, catalog.evaluate_defaults)
            if decision["promote"]:
                promote(trained["name"], trained["version"], root, decision)
            decisions.append({**trained, **decision})
    return decisions


@flow(name="train", task_runner=ThreadPoolTaskRunner(max_workers=1))
def train(latents: list[int] | None = None, losses: list[str] | None = None, epochs: int | None = None,
          format: str | None = None, data_root: str | None = None) -> dict[str, Any]:
    """Train the requested latent sizes (default all four) with the catalog's loss (or each of
    ``losses``) on the published dataset; returns one entry per model with its decision."""
    catalog = Catalog.load(data_root)
    latents, losses = check_train_args(latents, losses, epochs, catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    logger = get_run_logger()
    logger.info("train: latent %s, loss %s on %s", latents, losses, manifest)
    models = _train_and_decide(catalog, manifest, latents, losses, catalog.train_defaults, epochs)
    return {"dataset_version": json.loads(manifest.read_text())["dataset_version"], "registry": registry_uri(catalog),
            "models": models}


@flow(name="retrain", task_runner=ThreadPoolTaskRunner(max_workers=1))
def retrain(latents: list[int] | None = None, losses: list[str] | None = None, epochs: int | None = None,
            format: str | None = None, data_root: str | None = None) -> dict[str, Any]:
    """Retrain the families whose champion is older than the published dataset."""
    catalog = Catalog.load(data_root)
    latents, losses = check_train_args(latents, losses, epochs, catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    version = json.loads(manifest.read_text())["dataset_version"]
    uri = registry_uri(catalog)
    logger = get_run_logger()
    stale: list[tuple[str, int]] = []
    unchanged = []
    for loss in losses:
        for latent in latents:
            champion = promotion.champion_or_none(latent, loss, uri)
            name = model_name(latent, loss)
            done = promotion.trained_on(name, version, uri)
            if champion is not None and (champion["tags"].get("dataset_version") == version or done):
                unchanged.append({"name": name, "champion_version": champion["version"],
                                  "dataset_version": version, "action": "none",
                                  "reason": ("the champion was trained on the published dataset"
                                             if champion["tags"].get("dataset_version") == version else
                                             f"v{done[-1]} was trained on it and not promoted")})
            else:
                stale.append((loss, latent))
    for u in unchanged:
        logger.info("%s: nothing to do on dataset %s (%s; champion v%d)", u["name"], version, u["reason"],
                    u["champion_version"])
    models = []
    for loss, latent in stale:
        models += _train_and_decide(catalog, manifest, [latent], [loss], catalog.train_defaults, epochs)
    if not stale:
        logger.info("retrain: the dataset (%s) is unchanged for every model family; nothing trained", version)
    return {"dataset_version": version, "registry": uri, "unchanged": unchanged, "models": models,
            "trained": len(models)}
