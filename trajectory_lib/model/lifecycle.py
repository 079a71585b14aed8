"""One training as one registry version: train (resumable; one trainer per folder), log the
MLflow run, register a version (no alias: promotion is decided elsewhere), draw the loss curve.

The register lock in the training folder makes train + log + register one step: an identical
training (same folder: same configuration, budget and dataset) running elsewhere is waited for,
and then the version it registered is reused instead of training and registering again. The pca
baseline (model/pca.py) goes through the same lock in its own folder (:func:`fit_and_register_baseline`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trajectory_lib.core.fileio import exclusive_lock
from trajectory_lib.model import registry
from trajectory_lib.model.checkpoint import CHECKPOINT, WEIGHTS, read_checkpoint_state
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig

REGISTER_LOCK = ".register.lock"  # in the training folder


@dataclass(frozen=True)
class RegisteredTraining:
    name: str
    version: int
    run_id: str
    best_val_loss: float
    best_epoch: int
    epochs_run: int
    stopped_early: bool
    weights: Path
    samples_per_s: float  # the fastest epoch's
    loss_curve: Path | None  # None when reused (the first training drew it)
    reused: bool  # an identical training registered this version

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version, "run_id": self.run_id, "best_val_loss": self.best_val_loss,
                "best_epoch": self.best_epoch, "epochs_run": self.epochs_run, "stopped_early": self.stopped_early,
                "weights": str(self.weights), "samples_per_s": self.samples_per_s,
                "loss_curve": str(self.loss_curve or ""), "reused": self.reused}


def train_and_register(model_cfg: ModelConfig, loss_cfg: LossConfig, loop: TrainConfig,
                       manifest_path: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, recipe: str,
                       run_key: str, uri: str, data_format: str, loss_curve_path: str | os.PathLike[str],
                       artifact_root: str | os.PathLike[str] | None = None,
                       stream_copy_dir: str | os.PathLike[str] | None = None,
                       on_epoch: Callable[[Any], None] | None = None,
                       on_wait: Callable[[], None] | None = None) -> RegisteredTraining:
    """Train (or resume) in ``out_dir``, log the run (tagged ``run_key``), register a version of
    the family; or reuse the version an identical training registered."""
    from trajectory_lib.model import training
    from trajectory_lib.model.plots import loss_curve

    out = Path(out_dir)
    name = registry.model_name(model_cfg.latent, recipe, data_format)
    with exclusive_lock(out / REGISTER_LOCK, on_wait=on_wait):
        done = registry.version_of_run_key(name, run_key, uri)
        if done is not None:
            return _reused(done, out)
        result = training.train(model_cfg, loss_cfg, loop, manifest_path, out, callbacks=[on_epoch] if on_epoch else [],
                                stream_copy_dir=stream_copy_dir, recipe=recipe)
        run_id = registry.log_training(result, uri, artifact_root=artifact_root, extra_tags={"run_key": run_key},
                                       data_format=data_format)
        version = registry.register(run_id, name, uri, alias=None)
    figure = loss_curve(result.history, Path(loss_curve_path), title=f"{name} on dataset {result.dataset_version}")
    return RegisteredTraining(name, version, run_id, result.best_val_loss, result.best_epoch, result.epochs_run,
                              result.stopped_early, result.weights,
                              max((h.samples_per_s for h in result.history), default=0.0), figure, reused=False)


def baseline_run_key(latent: int, dataset_version: str) -> str:
    """Names one pca fit: the format, the latent size and the dataset (a fit has no other setting)."""
    from trajectory_lib.model.formats import PCA_FORMAT

    return f"{PCA_FORMAT}/latent{latent}/{dataset_version}"


def fit_and_register_baseline(manifest_path: str | os.PathLike[str], latent: int, out_dir: str | os.PathLike[str], *,
                              uri: str, data_format: str, artifact_root: str | os.PathLike[str] | None = None,
                              on_wait: Callable[[], None] | None = None) -> dict[str, Any]:
    """Fit the pca baseline of ``latent`` components, log and register it as a new version of
    ``pca-latent{k}``; or reuse the version an identical fit (same dataset) registered. Returns
    {name, version, run_id, weights, explained, reused}."""
    import json

    from trajectory_lib.model import pca

    out = Path(out_dir)
    name = registry.model_name(latent, registry.PCA, data_format)
    version = json.loads(Path(manifest_path).read_text())["dataset_version"]
    key = baseline_run_key(latent, version)
    with exclusive_lock(out / REGISTER_LOCK, on_wait=on_wait):
        done = registry.version_of_run_key(name, key, uri)
        if done is not None:
            sidecar = json.loads((out / pca.SIDECAR).read_text()) if (out / pca.SIDECAR).exists() else {}
            return {"name": name, "version": done["version"], "run_id": done["run_id"], "weights": out / pca.WEIGHTS,
                    "explained": float(sidecar.get("explained", float("nan"))), "reused": True}
        model = pca.fit_pca(manifest_path, latent)
        weights, sidecar_path = pca.save(model, out)
        run_id = registry.log_baseline(weights, sidecar_path, uri, artifact_root=artifact_root, data_format=data_format,
                                       extra_tags={"run_key": key})
        model_version = registry.register(run_id, name, uri, alias=None)
    return {"name": name, "version": model_version, "run_id": run_id, "weights": weights,
            "explained": float(model.meta["explained"]), "reused": False}


def _reused(done: dict[str, Any], out: Path) -> RegisteredTraining:
    """The version an identical training registered, read back from its folder's checkpoint."""
    state = read_checkpoint_state(out / CHECKPOINT)
    speed = max((h.get("samples_per_s", 0.0) for h in state.get("history", [])), default=0.0)
    return RegisteredTraining(done["name"], done["version"], done["run_id"], state["best_val_loss"],
                              state["best_epoch"], state["epoch"], state["stopped_early"], out / WEIGHTS, speed,
                              None, reused=True)
