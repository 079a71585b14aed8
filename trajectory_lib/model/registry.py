"""MLflow tracking and model registry for CVAE trainings (imported lazily).

One run per training: params (the three configs, flattened), per-epoch metrics (step =
epoch), artifacts (``model/model.safetensors`` + ``model/model.json``, ``config.json``,
``loss_curve.png``) and tags (dataset version, code version, early-stopping epoch). One
registered model per family, ``cvae-latent{k}`` or ``cvae-latent{k}-task-space``; promotion
moves the ``champion`` alias. Loading reads the safetensors artifact only (never pickle,
never mlflow.pytorch) and checks the task list against the dataset's.

Store: ``$MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<data_root>/06_models/mlflow.db``
(the caller passes that default path); artifacts go under ``artifact_root`` (default: an
``mlartifacts`` folder beside the database), never into the working directory.
All calls go through an ``MlflowClient`` bound to the URI: no global MLflow state.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from trajectory_lib import __version__
from trajectory_lib.core.fileio import sha256_file

EXPERIMENT = "cvae-training"
CHAMPION = "champion"
PCA = "pca"  # the linear baseline's recipe name


class TaskMismatch(ValueError):
    """A model and a dataset with different task lists (the label would mean another category)."""


class ModelFilesMissing(LookupError):
    """A registered version whose weights or sidecar are gone from its run's artifacts."""


def is_missing(exc: Exception) -> bool:
    """An MLflow error that means "no such model / alias", not trouble reaching the store."""
    code = getattr(exc, "error_code", "")
    return code == "RESOURCE_DOES_NOT_EXIST" or (code == "INVALID_PARAMETER_VALUE" and "not found" in str(exc))


def tracking_uri(default_db: str | os.PathLike[str]) -> str:
    """``$MLFLOW_TRACKING_URI`` when set, else SQLite at ``default_db``."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    Path(default_db).parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{Path(default_db).resolve()}"


DEFAULT_FORMAT = "simplified"  # the Quick, Draw! format whose families carry no suffix


def model_name(latent: int, recipe: str, data_format: str = DEFAULT_FORMAT) -> str:
    """Registered-model family of a recipe (model/config.py) on a data format: ``cvae-latent64``
    for the paper's, ``cvae-latent64-<recipe>`` for another (``cvae-latent64-fit``),
    ``pca-latent64`` for the linear baseline (model/pca.py); models trained on another format
    than simplified add it (``cvae-latent64-fit-raw``), so incomparable models never share a
    family, and the simplified families keep the names they always had."""
    base = f"pca-latent{latent}" if recipe == PCA else f"cvae-latent{latent}" + ("" if recipe == "paper" else f"-{recipe}")
    return base if data_format == DEFAULT_FORMAT else f"{base}-{data_format}"


def data_format_of(manifest_path: str | os.PathLike[str]) -> str:
    """The Quick, Draw! format of a published dataset: its manifest's folder (the catalog's
    ``shard_manifest``: 05_model_input/shards/{format}/manifest.json)."""
    return Path(manifest_path).resolve().parent.name


def mlflow_client(uri: str) -> Any:
    """An MLflow client whose tracking store and model registry are both ``uri``."""
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri, registry_uri=uri)


def default_artifacts(uri: str) -> Path:
    if uri.startswith("sqlite:///"):
        return Path(uri[len("sqlite:///"):]).parent / "mlartifacts"
    return Path(tempfile.gettempdir()) / "trajectory_lib-mlartifacts"


def experiment_id(client: Any, name: str, artifact_root: Path) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    artifact_root.mkdir(parents=True, exist_ok=True)
    return client.create_experiment(name, artifact_location=artifact_root.resolve().as_uri())


def _flatten(prefix: str, d: dict[str, Any]) -> dict[str, str]:
    return {f"{prefix}.{k}": json.dumps(v) if isinstance(v, (list, tuple, dict)) else str(v) for k, v in d.items()}


def log_training(result: Any, uri: str, *, artifact_root: str | os.PathLike[str] | None = None,
                 experiment: str = EXPERIMENT, run_name: str | None = None,
                 extra_tags: dict[str, str] | None = None, data_format: str = DEFAULT_FORMAT) -> str:
    """Log a TrainResult (training.py) as one MLflow run; returns the run id."""
    from mlflow.entities import Metric, Param

    from trajectory_lib.model.plots import loss_curve

    client = mlflow_client(uri)
    exp_id = experiment_id(client, experiment, Path(artifact_root) if artifact_root else default_artifacts(uri))
    name = model_name(result.model_config.latent, result.recipe, data_format)
    tags = {"dataset_version": result.dataset_version, "data_format": data_format, "code_version": __version__,
            "early_stopping_epoch": str(result.best_epoch), "stopped_early": str(result.stopped_early),
            "model_family": name, "recipe": result.recipe, "device": result.device,
            "weights_sha256": sha256_file(result.weights), **(extra_tags or {})}
    run = client.create_run(exp_id, run_name=run_name or name, tags=tags)
    run_id = run.info.run_id
    params = {**_flatten("model", asdict(result.model_config)), **_flatten("loss", asdict(result.loss_config)),
              **_flatten("train", asdict(result.train_config)),
              "latent": str(result.model_config.latent), "loss": result.loss_config.kind, "recipe": result.recipe,
              "tasks": json.dumps(result.tasks)}
    now = int(time.time() * 1000)
    metrics = []
    for h in result.history:
        values = {**{f"train_{k}": v for k, v in h.train.items()}, **{f"val_{k}": v for k, v in h.val.items()},
                  "samples_per_s": h.samples_per_s, "epoch_seconds": h.seconds}
        metrics += [Metric(k, float(v), now, h.epoch) for k, v in values.items() if not math.isnan(v)]
    metrics.append(Metric("best_val_loss", float(result.best_val_loss), now, result.best_epoch))
    for i in range(0, len(metrics), 1000):  # MLflow's batch limit
        client.log_batch(run_id, metrics=metrics[i:i + 1000],
                         params=[Param(k, v) for k, v in params.items()] if i == 0 else [])
    client.log_artifact(run_id, str(result.weights), "model")
    client.log_artifact(run_id, str(result.sidecar), "model")
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "config.json"
        cfg.write_text(json.dumps({"model": asdict(result.model_config), "loss": asdict(result.loss_config),
                                   "train": asdict(result.train_config), "tasks": result.tasks,
                                   "dataset_version": result.dataset_version}, indent=2))
        client.log_artifact(run_id, str(cfg))
        client.log_artifact(run_id, str(loss_curve(result.history, Path(tmp) / "loss_curve.png", title=name)))
    client.set_tag(run_id, "mlflow.runName", run_name or name)
    _make_durable(client, run_id)
    client.set_terminated(run_id)
    return run_id


def log_baseline(weights: str | os.PathLike[str], sidecar: str | os.PathLike[str], uri: str, *,
                 artifact_root: str | os.PathLike[str] | None = None, experiment: str = EXPERIMENT,
                 data_format: str = DEFAULT_FORMAT, extra_tags: dict[str, str] | None = None) -> str:
    """Log a saved pca baseline (model/pca.py) as one MLflow run like a training's: the same
    ``model`` artifacts, tags and params, so it registers and evaluates like a CVAE."""
    from mlflow.entities import Metric, Param

    meta = json.loads(Path(sidecar).read_text())
    latent = int(meta["model_config"]["latent"])
    name = model_name(latent, PCA, data_format)
    client = mlflow_client(uri)
    exp_id = experiment_id(client, experiment, Path(artifact_root) if artifact_root else default_artifacts(uri))
    run = client.create_run(exp_id, run_name=name, tags={
        "dataset_version": meta["dataset_version"], "data_format": data_format, "code_version": __version__,
        "model_family": name,
        "recipe": PCA, "stopped_early": "False", "early_stopping_epoch": "0", "device": "cpu",
        "weights_sha256": sha256_file(weights), **(extra_tags or {})})
    run_id = run.info.run_id
    client.log_batch(run_id, metrics=[Metric("explained_variance", float(meta["explained"]), int(time.time() * 1000), 0),
                                      Metric("noise_variance", float(meta["noise_var"]), int(time.time() * 1000), 0)],
                     params=[Param("latent", str(latent)), Param("recipe", PCA), Param("tasks", json.dumps(meta["tasks"]))])
    client.log_artifact(run_id, str(weights), "model")
    client.log_artifact(run_id, str(sidecar), "model")
    _make_durable(client, run_id)
    client.set_terminated(run_id)
    return run_id


def register(run_id: str, name: str, uri: str, alias: str | None = CHAMPION) -> int:
    """A new version of registered model ``name`` from the run's ``model`` artifacts; moves
    ``alias`` to it (None: register only). Returns the version number."""
    from mlflow.exceptions import MlflowException

    client = mlflow_client(uri)
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name)
    run = client.get_run(run_id)
    mv = client.create_model_version(name, source=f"{run.info.artifact_uri}/model", run_id=run_id,
                                     tags={"dataset_version": run.data.tags.get("dataset_version", "")})
    if alias:
        client.set_registered_model_alias(name, alias, mv.version)
    return int(mv.version)


def version_of_run_key(name: str, run_key: str, uri: str) -> dict[str, Any] | None:
    """The newest version of ``name`` whose run carries the tag ``run_key`` (the training
    folder's key: same configuration, budget and dataset), or None."""
    client = mlflow_client(uri)
    try:
        versions = client.search_model_versions(f"name='{name}'")
    except Exception as exc:
        if is_missing(exc):
            return None
        raise
    for mv in sorted(versions, key=lambda v: -int(v.version)):
        run = client.get_run(mv.run_id)
        if run.data.tags.get("run_key") == run_key:
            return {"name": name, "version": int(mv.version), "run_id": mv.run_id, "tags": dict(run.data.tags)}
    return None


def get_champion(name: str, uri: str) -> dict[str, Any]:
    """The version behind ``name@champion``: {name, version, run_id, source, tags}."""
    mv = mlflow_client(uri).get_model_version_by_alias(name, CHAMPION)
    return {"name": name, "version": int(mv.version), "run_id": mv.run_id, "source": mv.source, "tags": dict(mv.tags)}


def run_id_of(uri_model: str, client: Any) -> str:
    """``models:/name@alias``, ``models:/name/version`` or ``runs:/<run_id>[/model]`` -> run id."""
    if uri_model.startswith("models:/"):
        ref = uri_model[len("models:/"):]
        if "@" in ref:
            name, alias = ref.split("@", 1)
            return client.get_model_version_by_alias(name, alias).run_id
        name, _, version = ref.rpartition("/")
        if not name or not version.isdigit():
            raise ValueError(f"{uri_model!r}: expected models:/<name>@<alias> or models:/<name>/<version>")
        return client.get_model_version(name, version).run_id
    if uri_model.startswith("runs:/"):
        return uri_model[len("runs:/"):].split("/", 1)[0]
    raise ValueError(f"{uri_model!r}: expected models:/<name>@<alias>, models:/<name>/<version> or runs:/<run_id>")


def load_model(model_uri: str, uri: str, *, tasks: Sequence[str] | None = None,
               manifest_path: str | os.PathLike[str] | None = None, device: str = "cpu",
               cache_dir: str | os.PathLike[str] | None = None) -> tuple[Any, dict[str, Any]]:
    """(CVAE in eval mode, metadata) from the registry, reading ``model.safetensors`` only.

    ``tasks`` or a dataset ``manifest_path``: the model's task list must equal it (the label is
    an index into it), else ValueError. Metadata: the sidecar plus run_id and model_uri."""
    from trajectory_lib.model.checkpoint import WEIGHTS, load_weights

    client = mlflow_client(uri)
    run_id = run_id_of(model_uri, client)
    with tempfile.TemporaryDirectory(prefix="cvae-") as tmp:
        dst = Path(cache_dir) if cache_dir else Path(tmp)  # cache_dir: keep the downloaded files
        dst.mkdir(parents=True, exist_ok=True)
        local = _download_model(client, run_id, dst, model_uri)  # weights + sidecar only
        model, meta = load_weights(local / WEIGHTS, device=device)
    if manifest_path is not None:
        tasks = json.loads(Path(manifest_path).read_text())["tasks"]
    if tasks is not None and list(tasks) != list(meta["tasks"]):
        raise TaskMismatch(f"{model_uri} was trained on tasks {meta['tasks']}, the dataset has {list(tasks)}: "
                         "labels would mean other categories")
    return model, {**meta, "run_id": run_id, "model_uri": model_uri}


def _download_model(client: Any, run_id: str, dst: Path, label: str) -> Path:
    """The run's ``model`` artifacts in ``dst``; ModelFilesMissing (one line naming the model and
    the file) when the weights or the sidecar are gone."""
    from trajectory_lib.model.checkpoint import SIDECAR, WEIGHTS

    run = client.get_run(run_id)
    where = f"{run.info.artifact_uri}/model"
    family = run.data.tags.get("model_family")
    label = f"{family} ({label})" if family and family not in label else label
    try:
        local = Path(client.download_artifacts(run_id, "model", str(dst)))
    except Exception as exc:  # a local store raises OSError, a server MlflowException
        if isinstance(exc, OSError) or is_missing(exc):
            raise ModelFilesMissing(f"{label} (run {run_id}): its artifacts {where} are gone, the model is missing; "
                                    "train it again (`flow run train`); `flow registry check` lists every such "
                                    "version") from None
        raise
    for name in (WEIGHTS, SIDECAR):
        if not (local / name).is_file():
            raise ModelFilesMissing(f"{label} (run {run_id}): {name} is missing from {where}; train it again "
                                    "(`flow run train`); `flow registry check` lists every such version")
    return local


def check_registry(uri: str) -> list[dict[str, Any]]:
    """Every registered version of every model, with its problems (empty: whole): the weights and
    sidecar present in the run's artifacts, the weights' sha256 equal to the run's
    ``weights_sha256`` tag (runs logged before the tag: the sidecar's) and to the sidecar's, and
    each alias on a whole version. Rows: name, version, run_id, aliases, problems."""
    from trajectory_lib.model.checkpoint import SIDECAR, WEIGHTS

    client = mlflow_client(uri)
    rows = []
    for rm in client.search_registered_models():
        aliases: dict[str, list[str]] = {}
        for alias, version in (rm.aliases or {}).items():
            aliases.setdefault(str(version), []).append(alias)
        for mv in client.search_model_versions(f"name='{rm.name}'"):
            problems: list[str] = []
            with tempfile.TemporaryDirectory(prefix="registry-check-") as tmp:
                try:
                    local = _download_model(client, mv.run_id, Path(tmp), f"{rm.name} v{mv.version}")
                except ModelFilesMissing as exc:
                    problems.append(str(exc))
                except Exception as exc:  # a run deleted from the store, an unreadable store
                    problems.append(f"{rm.name} v{mv.version} (run {mv.run_id}): {type(exc).__name__}: {exc}")
                else:
                    actual = sha256_file(local / WEIGHTS)
                    side = json.loads((local / SIDECAR).read_text()).get("weights_sha256")
                    tagged = client.get_run(mv.run_id).data.tags.get("weights_sha256", side)
                    if actual != tagged:
                        problems.append(f"{WEIGHTS}: sha256 {actual[:12]} differs from the run's tag {str(tagged)[:12]}")
                    if actual != side:
                        problems.append(f"{WEIGHTS}: sha256 {actual[:12]} differs from its {SIDECAR} {str(side)[:12]}")
            rows.append({"name": rm.name, "version": int(mv.version), "run_id": mv.run_id,
                         "aliases": aliases.get(str(mv.version), []), "problems": problems})
    return sorted(rows, key=lambda r: (r["name"], r["version"]))


def dataset_versions_in_use(uri: str) -> set[str]:
    """The dataset versions that registered model versions were trained on (their tags): a
    dataset gc keeps them, so each model stays verifiable against the data it saw."""
    client = mlflow_client(uri)
    try:
        return {mv.tags.get("dataset_version", "") for rm in client.search_registered_models()
                for mv in client.search_model_versions(f"name='{rm.name}'")} - {""}
    except Exception as exc:
        if is_missing(exc):
            return set()
        raise


def _make_durable(client: Any, run_id: str) -> None:
    """fsync a run's local artifacts (files, then folders): a version is registered only after
    its weights and sidecar are on disk, not in the page cache. Remote stores do their own."""
    from trajectory_lib.core.fileio import fsync_tree

    root = client.get_run(run_id).info.artifact_uri
    if root.startswith("file://"):
        from urllib.parse import unquote, urlparse

        fsync_tree(Path(unquote(urlparse(root).path)))
