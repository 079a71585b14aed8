"""Tasks of the ISO 9283 evaluation: score one model into a part (cached), publish the tables."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

import trajectory_lib.evaluation.commands as commands_mod
import trajectory_lib.evaluation.config as eval_config_mod
import trajectory_lib.evaluation.dump as dump_mod
import trajectory_lib.evaluation.run as run_mod
import trajectory_lib.evaluation.sampling as sampling_mod
import trajectory_lib.evaluation.study as study_mod
import trajectory_lib.metrics.iso9283 as iso_mod
import trajectory_lib.dataset.shards as shards_mod
import trajectory_lib.metrics.tables as tables_mod
import trajectory_lib.model.checkpoint as checkpoint_mod
import trajectory_lib.model.config as model_config_mod
import trajectory_lib.model.cvae as cvae_mod
import trajectory_lib.model.inference as inference_mod
import trajectory_lib.model.losses as losses_mod
import trajectory_lib.model.pca as pca_mod
import trajectory_lib.model.registry as registry_mod
import trajectory_lib.model.torch_fk as torch_fk_mod
import trajectory_lib.sketches.canvas as canvas_mod
from tasks.caching import stage_cache_policy, with_outputs
from tasks.train import registry_uri
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.evaluation.config import EvalConfig

_MODULES = [commands_mod, eval_config_mod, dump_mod, run_mod, sampling_mod, study_mod, iso_mod, tables_mod, cvae_mod,
            registry_mod, torch_fk_mod, shards_mod, checkpoint_mod, canvas_mod, inference_mod, losses_mod,
            model_config_mod, pca_mod]


def settings_key(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]


def _registry_key(params: dict[str, Any]) -> str:
    return registry_uri(Catalog.load(params["data_root"]))


@task(task_run_name="evaluate[{family}]",
      cache_policy=stage_cache_policy(_MODULES, file_params=("manifest_path",), extra=_registry_key,
                                      exclude=("model_uri", "family")),
      persist_result=True)
def evaluate_model(model_uri: str, run_id: str, family: str, manifest_path: str, settings: dict[str, Any],
                   data_root: str, dump: bool = False) -> dict[str, Any]:
    """Score one registered model (``run_id`` pins which one: an alias may move) into its part."""
    catalog = Catalog.load(data_root)
    cfg = EvalConfig.from_dict(settings)
    version = json.loads(Path(manifest_path).read_text())["dataset_version"]
    part = catalog.path("evaluation_parts", dataset_version=version, run_id=run_id, settings_key=settings_key(settings))
    run_mod.evaluate_part(f"runs:/{run_id}", registry_uri(catalog), manifest_path, cfg, part, dump=dump)
    parts = run_mod.parts_of(part)  # with refine_steps, the refined family's part too; pca: task-mean
    infos = [json.loads((p / "model.json").read_text()) for p in parts]
    get_run_logger().info("%s v%s (run %s) scored on %s%s", family, infos[0]["model_version"], run_id, version,
                          f", also as {infos[1]['model']}" if len(infos) > 1 else "")
    outputs = [p / name for p in parts for name in [f"{n}.parquet" for n in run_mod.PART_TABLES]
               + ["figures.npz", "model.json"] + (["samples.h5"] if dump else [])]
    return with_outputs({"parts": [str(p) for p in parts], "models": infos}, *outputs)


@task(task_run_name="publish-evaluation", cache_policy=NO_CACHE)
def publish_evaluation(parts: list[str], data_root: str, dump_samples: str | None = None) -> dict[str, Any]:
    """Every table and figure from the parts (overwrites the previous evaluation's)."""
    catalog = Catalog.load(data_root)
    result = run_mod.publish(parts, lambda n: catalog.path("metric_tables", table=n),
                             lambda n: catalog.path("figures", name=n), dump_samples)
    logged = run_mod.log_evaluation(result, parts, registry_uri(catalog))
    get_run_logger().info("evaluation: %d tables, %d figures; each model's rows, figures and settings logged to its "
                          "MLflow run (%d runs)", len(result["tables"]), len(result["figures"]), len(logged))
    return {**result, "mlflow_artifacts": logged}
