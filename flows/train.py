"""Flows ``train`` and ``retrain``: the CVAE at the paper's latent sizes, kept in an MLflow registry.

``train`` (steps):
1. find the published dataset (the shard manifest) and check it;
2. train each requested latent size x recipe (cached: a rerun on the same dataset and settings
   trains nothing; an interrupted training resumes from its last epoch checkpoint); recipe
   ``pca`` fits the linear baseline (model/pca.py, seconds), which comes with every default run;
3. register each as a new version of its family (``cvae-latent{k}`` for the paper's recipe,
   ``cvae-latent{k}-<recipe>`` otherwise, ``pca-latent{k}``) and move the ``champion`` alias by
   the promotion rule (promotion.py).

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

from flows.settling import settle
from tasks.train import fit_pca_baseline, promote, registry_uri, train_cvae
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import ConfigError
from trajectory_lib.dataset.shards import verify
from trajectory_lib.dataset import versions
from trajectory_lib.evaluation.config import EvalConfig
from trajectory_lib.evaluation.run import path_accuracy_score
from trajectory_lib.model import promotion
from trajectory_lib.model.config import LATENT_SIZES, TrainSection, default_recipe
from trajectory_lib.model.config import recipes as catalog_recipes
from trajectory_lib.model.registry import PCA, data_format_of, model_name


class NoDataset(RuntimeError):
    """No published dataset to train on."""


def recipe_names(train_section: dict[str, Any]) -> list[str]:
    """Every family a run can train: the catalog's recipes and the pca baseline."""
    return [*catalog_recipes(train_section), PCA]


def check_train_args(latents: list[int] | None, recipe_list: list[str] | None, epochs: int | None,
                     train_section: dict[str, Any]) -> tuple[list[int], list[str]]:
    """The latent sizes and recipes to train (default: the catalog's recipe and the pca
    baseline); ConfigError (one line) on a bad value, an unknown recipe or a recipe whose
    configuration is invalid."""
    lat = list(latents or LATENT_SIZES)
    bad = [k for k in lat if k not in LATENT_SIZES]
    if bad or len(set(lat)) != len(lat):
        raise ConfigError(f"latent sizes {lat}: each must be one of {list(LATENT_SIZES)}, without repeats")
    names = list(recipe_list or [default_recipe(train_section), PCA])
    known = recipe_names(train_section)
    if any(r not in known for r in names) or len(set(names)) != len(names):
        raise ConfigError(f"recipes {names}: each must be one of {known}, without repeats")
    for r in names:
        if r != PCA:
            TrainSection.from_dict(train_section, recipe=r)  # its configuration, checked before any work
    if epochs is not None and (not isinstance(epochs, int) or isinstance(epochs, bool) or epochs < 1):
        raise ConfigError(f"epochs = {epochs!r}: must be an integer >= 1")
    return lat, names


def published_manifest(catalog: Catalog, fmt: str | None) -> Path:
    """The current version of the dataset of ``fmt`` (default: the catalog's run.ingest.format),
    verified: its own manifest (dataset/versions.py), so every step of one run reads that version
    even when a build publishes a newer one meanwhile."""
    fmt = fmt or catalog.run_defaults.get("ingest", {}).get("format", "simplified")
    pointer = catalog.path("shard_manifest", format=fmt)
    if not pointer.exists():
        raise NoDataset(f"no published dataset at {pointer}: run `flow run build-dataset` first")
    manifest = versions.resolve(pointer.parent, None)
    problems = verify(manifest)
    if problems:
        raise NoDataset(f"the dataset at {manifest} fails verification ({problems[0]}; "
                        f"{len(problems)} problem(s)): rebuild it with `flow run build-dataset`")
    return manifest


def _train_and_decide(catalog: Catalog, manifest: Path, latents: list[int], recipe_list: list[str],
                      train_section: dict[str, Any], epochs: int | None) -> list[dict[str, Any]]:
    """Train one challenger per family (one at a time: each uses both cores), then promote by
    the rule. Returns one decision per family."""
    root = str(catalog.data_root)
    uri = registry_uri(catalog)
    cfg = EvalConfig.from_dict(catalog.evaluate_defaults)

    def scorer(model_uri: str) -> float:  # the promotion score: val path accuracy (cm), evaluation/run.py
        return path_accuracy_score(model_uri, uri, manifest, cfg, "val")[0]

    decisions = []
    for recipe in recipe_list:
        for latent in latents:
            if recipe == PCA:
                fit, kwargs = fit_pca_baseline, dict(manifest_path=str(manifest), latent=latent, data_root=root)
            else:
                fit, kwargs = train_cvae, dict(manifest_path=str(manifest), latent=latent, recipe=recipe,
                                               train_section=train_section, data_root=root, epochs=epochs)
            trained = settle(fit, kwargs, fit.submit(**kwargs)).result()
            if not promotion.version_is(trained["name"], trained["version"], trained["run_id"], uri):
                # a cache hit naming a version this registry does not hold (the store was reset)
                get_run_logger().info("%s v%d is not in %s: training again", trained["name"], trained["version"], uri)
                trained = fit.with_options(refresh_cache=True).submit(**kwargs).result()
            decision = promotion.decide(trained["name"], trained["version"], uri, scorer)
            if decision["promote"]:
                promote(trained["name"], trained["version"], root, decision)
            decisions.append({**trained, **decision})
    return decisions


@flow(name="train", task_runner=ThreadPoolTaskRunner(max_workers=1))
def train(latents: list[int] | None = None, recipes: list[str] | None = None, epochs: int | None = None,
          format: str | None = None, data_root: str | None = None) -> dict[str, Any]:
    """Train the requested latent sizes (default all four) with the catalog's recipe and the
    pca baseline (or each of ``recipes``) on the published dataset; returns one entry per
    model with its decision."""
    catalog = Catalog.load(data_root)
    latents, recipes = check_train_args(latents, recipes, epochs, catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    logger = get_run_logger()
    logger.info("train: latent %s, recipes %s on %s", latents, recipes, manifest)
    models = _train_and_decide(catalog, manifest, latents, recipes, catalog.train_defaults, epochs)
    return {"dataset_version": json.loads(manifest.read_text())["dataset_version"], "registry": registry_uri(catalog),
            "models": models}


@flow(name="retrain", task_runner=ThreadPoolTaskRunner(max_workers=1))
def retrain(latents: list[int] | None = None, recipes: list[str] | None = None, epochs: int | None = None,
            format: str | None = None, data_root: str | None = None) -> dict[str, Any]:
    """Retrain the families whose champion is older than the published dataset."""
    catalog = Catalog.load(data_root)
    latents, recipes = check_train_args(latents, recipes, epochs, catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    version = json.loads(manifest.read_text())["dataset_version"]
    uri = registry_uri(catalog)
    logger = get_run_logger()
    stale: list[tuple[str, int]] = []
    unchanged = []
    for recipe in recipes:
        for latent in latents:
            fmt = data_format_of(manifest)
            champion = promotion.champion_or_none(latent, recipe, uri, fmt)
            name = model_name(latent, recipe, fmt)
            done = promotion.trained_on(name, version, uri)
            if champion is not None and (champion["tags"].get("dataset_version") == version or done):
                unchanged.append({"name": name, "champion_version": champion["version"],
                                  "dataset_version": version, "action": "none",
                                  "reason": ("the champion was trained on the published dataset"
                                             if champion["tags"].get("dataset_version") == version else
                                             f"v{done[-1]} was trained on it and not promoted")})
            else:
                stale.append((recipe, latent))
    for u in unchanged:
        logger.info("%s: nothing to do on dataset %s (%s; champion v%d)", u["name"], version, u["reason"],
                    u["champion_version"])
    models = []
    for recipe, latent in stale:
        models += _train_and_decide(catalog, manifest, [latent], [recipe], catalog.train_defaults, epochs)
    if not stale:
        logger.info("retrain: the dataset (%s) is unchanged for every model family; nothing trained", version)
    return {"dataset_version": version, "registry": uri, "unchanged": unchanged, "models": models,
            "trained": len(models)}
