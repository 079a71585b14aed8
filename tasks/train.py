"""Tasks training the CVAE and keeping the model registry (MLflow): paths in, paths out."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

import trajectory_lib.core.hashing as hashing_mod
import trajectory_lib.dataset.shards as shards_mod
import trajectory_lib.model.checkpoint as checkpoint_mod
import trajectory_lib.model.config as model_config_mod
import trajectory_lib.model.cvae as cvae_mod
import trajectory_lib.model.data as data_mod
import trajectory_lib.model.lifecycle as lifecycle_mod
import trajectory_lib.model.losses as losses_mod
import trajectory_lib.model.pca as pca_mod
import trajectory_lib.model.promotion as promotion_mod
import trajectory_lib.model.registry as registry_mod
import trajectory_lib.model.torch_fk as torch_fk_mod
import trajectory_lib.model.training as training_mod
import trajectory_lib.robot.panda as panda_mod
from tasks.caching import stage_cache_policy, with_outputs
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.model.config import TrainSection


_MODULES = [hashing_mod, shards_mod, checkpoint_mod, model_config_mod, cvae_mod, data_mod, losses_mod, registry_mod,
            torch_fk_mod, training_mod, panda_mod, lifecycle_mod]


def registry_uri(catalog: Catalog) -> str:
    """$MLFLOW_TRACKING_URI, else the SQLite store under the data root."""
    return registry_mod.tracking_uri(catalog.path("model_registry"))


def train_configs(train_section: dict[str, Any], latent: int, recipe: str, epochs: int | None = None):
    """(model, loss, loop) configs: the catalog's section with ``recipe``'s overrides and this
    run's latent size and epochs."""
    section = TrainSection.from_dict(train_section, recipe=recipe, latent=latent)
    loop = section.loop if epochs is None else replace(section.loop, epochs=epochs)
    loop = replace(loop, progress=loop.progress and sys.stderr.isatty())  # no bars in worker logs
    model_cfg = section.model
    model_config_mod.train_from_dict({k: v for k, v in loop.__dict__.items()})  # range checks of the override
    return model_cfg, section.loss, loop


def _artifact_root(catalog: Catalog, uri: str) -> Any:
    """Artifacts under the data root only for the local default store; a server keeps its own."""
    local = uri == registry_mod.tracking_uri(catalog.path("model_registry")) and "MLFLOW_TRACKING_URI" not in os.environ
    return catalog.path("mlflow_artifacts") if local else None


def _registry_key(params: dict[str, Any]) -> str:
    """A cached training names a run and version of one registry: the key holds which."""
    return registry_uri(Catalog.load(params["data_root"]))


@task(task_run_name="train[{recipe}/latent{latent}]",
      cache_policy=stage_cache_policy(_MODULES, file_params=("manifest_path",), extra=_registry_key),
      persist_result=True)
def train_cvae(manifest_path: str, latent: int, recipe: str, train_section: dict[str, Any], data_root: str,
               epochs: int | None = None) -> dict[str, Any]:
    """Train one CVAE (resuming its checkpoint after an interruption), log it as an MLflow run
    and register it as a new version of its model (model/lifecycle.py; no alias: promotion is
    the flow's decision). This task resolves the paths and reports progress."""
    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    version = json.loads(Path(manifest_path).read_text())["dataset_version"]
    model_cfg, loss_cfg, loop = train_configs(train_section, latent, recipe, epochs)
    key = training_mod.run_key(model_cfg, loss_cfg, loop, version)
    out_dir = catalog.path("model_dir", dataset_version=version, recipe=recipe, latent=latent, run_key=key)

    def report(m: Any) -> None:
        logger.info("latent %d %s, epoch %d (step %d): train %.3f, val %.3f (tip max %.1f / mean %.1f mm), KL %.1f, "
                    "%d active units, %.0f samples/s%s", latent, recipe, m.epoch, m.step, m.train["total"],
                    m.val["total"], 1000 * m.val["tip_max"], 1000 * m.val["tip_mean"], m.val["kl"],
                    m.val["active_units"], m.samples_per_s, "" if m.improved else f" (best at epoch {m.best_epoch})")

    copy_dir = catalog.path("training_cache", dataset_version=version)
    data_mod.prune_stream_copies(copy_dir)  # copies of older dataset versions (only large, streamed splits have one)
    uri = registry_uri(catalog)
    done = lifecycle_mod.train_and_register(
        model_cfg, loss_cfg, loop, manifest_path, out_dir, recipe=recipe, run_key=key, uri=uri,
        data_format=registry_mod.data_format_of(manifest_path), artifact_root=_artifact_root(catalog, uri),
        stream_copy_dir=copy_dir, loss_curve_path=catalog.path("figures", name=f"loss_curve_{recipe}_latent{latent}"),
        on_epoch=report, on_wait=lambda: logger.info(
            "an identical training (same configuration and dataset) holds %s: waiting for it to finish", out_dir))
    if done.reused:
        logger.info("reusing %s v%d (run %s): the identical training registered it", done.name, done.version,
                    done.run_id)
    else:
        logger.info("%s v%d (run %s): best val loss %.3f at epoch %d of %d%s", done.name, done.version, done.run_id,
                    done.best_val_loss, done.best_epoch, done.epochs_run, " (early stop)" if done.stopped_early else "")
    # the loss curve is the latest training's figure: not an output to guard
    return with_outputs({**done.to_dict(), "latent": latent, "recipe": recipe, "dataset_version": version},
                        done.weights)


@task(task_run_name="promote[{name} v{version}]", cache_policy=NO_CACHE)
def promote(name: str, version: int, data_root: str, decision: dict[str, Any]) -> dict[str, Any]:
    """Move the ``champion`` alias to ``name`` v``version`` and record why on its run."""
    uri = registry_uri(Catalog.load(data_root))
    promotion_mod.set_champion(name, version, uri)
    get_run_logger().info("%s@champion -> v%d (%s)", name, version, decision.get("rule", ""))
    return {"name": name, "version": version, **decision}


@task(task_run_name="fit-pca[latent{latent}]",
      cache_policy=stage_cache_policy([*_MODULES, pca_mod], file_params=("manifest_path",), extra=_registry_key),
      persist_result=True)
def fit_pca_baseline(manifest_path: str, latent: int, data_root: str) -> dict[str, Any]:
    """Fit the linear baseline of ``latent`` components on the train split (seconds), log it as
    an MLflow run and register it as a new version of ``pca-latent{k}`` (no alias); an identical
    fit running elsewhere is waited for and its version reused (model/lifecycle.py)."""
    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    version = json.loads(Path(manifest_path).read_text())["dataset_version"]
    out_dir = catalog.path("model_dir", dataset_version=version, recipe=registry_mod.PCA, latent=latent,
                           run_key=pca_mod.PCA_FORMAT.rsplit("/", 1)[-1])
    uri = registry_uri(catalog)
    done = lifecycle_mod.fit_and_register_baseline(
        manifest_path, latent, out_dir, uri=uri, data_format=registry_mod.data_format_of(manifest_path),
        artifact_root=_artifact_root(catalog, uri), on_wait=lambda: logger.info(
            "an identical pca fit (same dataset) holds %s: waiting for it to finish", out_dir))
    name, model_version, run_id, weights = done["name"], done["version"], done["run_id"], done["weights"]
    if done["reused"]:
        logger.info("reusing %s v%d (run %s): the identical fit registered it", name, model_version, run_id)
    else:
        logger.info("%s v%d (run %s): %.1f %% of the residual variance in %d components", name, model_version,
                    run_id, 100 * done["explained"], latent)
    return with_outputs({"name": name, "version": model_version, "run_id": run_id, "latent": latent,
                         "recipe": registry_mod.PCA, "dataset_version": version, "best_val_loss": float("nan"),
                         "best_epoch": 0, "epochs_run": 0, "stopped_early": False, "weights": str(weights),
                         "loss_curve": "", "samples_per_s": 0.0, "reused": done["reused"]}, weights)
