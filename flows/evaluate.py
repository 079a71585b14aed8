"""Flow ``evaluate``: the ISO 9283 accuracy / repeatability of the registered models (paper Table 2).

Steps:
1. find the published dataset (verified) and the models: the ``champion`` of each requested
   family (``cvae-latent{k}``, ``-task-space``), or one ``model_uri``;
2. score each model on the command paths (cached per MLflow run, dataset and settings);
3. publish the Parquet tables (07_model_output/metrics) and figures (08_reporting/figures),
   and log the means to each model's MLflow run.
"""

from __future__ import annotations

import json
from typing import Any

from prefect import flow, get_run_logger
from prefect.task_runners import ThreadPoolTaskRunner

from flows import artifacts
from flows.settling import settle
from flows.train import published_manifest
from tasks.evaluate import evaluate_model, publish_evaluation
from tasks.train import registry_uri
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.model.registry import data_format_of
from trajectory_lib.core.config import ConfigError
from trajectory_lib.evaluation.config import EvalConfig
from trajectory_lib.evaluation.run import resolve_models
from trajectory_lib.model.config import LATENT_SIZES


class NoModels(RuntimeError):
    """Nothing in the registry to evaluate."""


def check_evaluate_args(latents: list[int] | None, recipes: list[str] | None, split: str | None,
                        eval_section: dict[str, Any], train_section: dict[str, Any] | None = None
                        ) -> tuple[list[int], list[str], dict[str, Any]]:
    """Latent sizes, recipes (default: every recipe of the catalog and the pca baseline; families
    never trained are skipped) and evaluation settings; ConfigError (one line) on a bad value."""
    from flows.train import recipe_names

    lat = list(latents or LATENT_SIZES)
    if any(k not in LATENT_SIZES for k in lat) or len(set(lat)) != len(lat):
        raise ConfigError(f"latent sizes {lat}: each must be one of {list(LATENT_SIZES)}, without repeats")
    known = recipe_names(train_section or {})
    names = list(recipes or known)
    if any(r not in known for r in names) or len(set(names)) != len(names):
        raise ConfigError(f"recipes {names}: each must be one of {known}, without repeats")
    settings = {**eval_section, **({"split": split} if split else {})}
    return lat, names, EvalConfig.from_dict(settings).to_dict()


@flow(name="evaluate", task_runner=ThreadPoolTaskRunner(max_workers=1))
def evaluate(latents: list[int] | None = None, recipes: list[str] | None = None, model_uri: str | None = None,
             split: str | None = None, format: str | None = None, data_root: str | None = None,
             dump_samples: str | None = None) -> dict[str, Any]:
    """Score the champions of the requested families (default: every latent size and recipe,
    skipping families never trained) or ``model_uri``; returns tables, figures and models."""
    catalog = Catalog.load(data_root)
    latents, recipes, settings = check_evaluate_args(latents, recipes, split, catalog.evaluate_defaults,
                                                     catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    uri = registry_uri(catalog)
    logger = get_run_logger()
    refs, missing = resolve_models(latents, recipes, uri, model_uri, data_format_of(manifest))
    if missing:
        logger.info("no champion for %s: not evaluated (train them with `flow run train`)", ", ".join(missing))
    if not refs:
        raise NoModels(f"no trained model in {uri} for latent {latents}, recipes {recipes}: run `flow run train` first")
    from trajectory_lib.model.registry import mlflow_client, run_id_of

    client = mlflow_client(uri)
    root = str(catalog.data_root)
    parts, models = [], []
    for ref in refs:
        run_id = run_id_of(ref.model_uri, client)
        kwargs = dict(model_uri=ref.model_uri, run_id=run_id, family=ref.family or ref.model_uri,
                      manifest_path=str(manifest), settings=settings, data_root=root, dump=bool(dump_samples))
        done = settle(evaluate_model, kwargs, evaluate_model.submit(**kwargs)).result()
        parts.extend(done["parts"])
        models.extend(done["models"])
    published = publish_evaluation(parts, root, dump_samples)
    m = json.loads(manifest.read_text())
    artifacts.table2(published["tables"]["table2"], settings["split"], m["dataset_version"], data_format_of(manifest))
    return {**published, "models": models, "missing": missing, "registry": uri, "settings": settings,
            "manifest": str(manifest), "tasks": m["tasks"], "train_per_task": m["counts"]["train"]}
