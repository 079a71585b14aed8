"""Tasks of generation for a robot and of the ROS 2 export (not cached: each run writes a bag)."""

from __future__ import annotations

from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from tasks.train import registry_uri
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.run import export_dataset, generate_for_robot, study_for_robot
from trajectory_lib.generation.study import StudySettings, rate_table


@task(task_run_name="generate[{task_name}]", cache_policy=NO_CACHE)
def generate_drawings(model_uri: str, manifest_path: str, task_name: str, settings: dict[str, Any], data_root: str,
                      out_dir: str, from_test: int | None = None, latent_prior_dir: str | None = None
                      ) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    result = generate_for_robot(model_uri, registry_uri(catalog), manifest_path, task_name,
                                GenerateConfig.from_dict(settings), out_dir, from_test,
                                summary_path=catalog.path("metric_tables", table="feasibility"),
                                latent_prior_dir=latent_prior_dir)
    for s in result["summaries"]:
        get_run_logger().info("%s v%s, %s (%s, %s): %d of %d feasible (%.0f%%), rejected: %s", s["model"],
                              s["model_version"], task_name, s["source"], "after repair" if s["repair"] else "as decoded",
                              s["feasible"], s["n"], 100 * s["feasibility_rate"], s["reasons"])
    return result


@task(task_run_name="recogniser[{manifest_path}]", cache_policy=NO_CACHE, retries=0)
def recogniser(manifest_path: str, data_root: str) -> str:
    """The dataset version's recogniser folder: trained once (rendered train split, logged in
    MLflow), then found on disk (evaluation/recogniser.py; its folder is its cache)."""
    import json

    from trajectory_lib.evaluation.recogniser import RecogniserConfig, fit_or_load

    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    cfg = RecogniserConfig()
    version = json.loads(open(manifest_path).read())["dataset_version"]
    folder = catalog.path("recogniser", dataset_version=version, settings_key=cfg.key())
    found = (folder / "recogniser.json").exists()
    rec, folder = fit_or_load(manifest_path, folder, cfg, registry_uri(catalog), progress=logger.info)
    logger.info("recogniser of dataset %s %s: val accuracy %.1f %% on %d val drawings (chance %.1f %%), %s",
                version, "found" if found else "trained", 100 * rec.info["val_accuracy"], rec.info["val_n"],
                100 / len(rec.tasks), folder)
    return str(folder)


@task(task_run_name="latent-prior[{kind}, {model_uri}]", cache_policy=NO_CACHE, retries=0)
def latent_prior(model_uri: str, manifest_path: str, data_root: str, kind: str = "parzen") -> str:
    """The model's latent prior of ``kind`` (model/latent_prior.py): fitted once per model run,
    dataset version and settings, then found on disk (its folder is its cache)."""
    import json
    from dataclasses import asdict

    from trajectory_lib.core.hashing import settings_key
    from trajectory_lib.generation.config import GenerateConfig
    from trajectory_lib.generation.run import fit_latent_prior
    from trajectory_lib.model.latent_prior import PARZEN_SCALE, DiffusionConfig
    from trajectory_lib.model.registry import mlflow_client, run_id_of

    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    uri = registry_uri(catalog)
    run_id = run_id_of(model_uri, mlflow_client(uri))
    version = json.loads(open(manifest_path).read())["dataset_version"]
    scale = GenerateConfig.from_dict(catalog.generate_defaults).parzen_scale or PARZEN_SCALE
    settings = {"kind": kind, **({"bandwidth_scale": scale} if kind == "parzen" else asdict(DiffusionConfig()))}
    folder = catalog.path("latent_prior", dataset_version=version, run_id=run_id, settings_key=settings_key(settings))
    found = (folder / "latent_prior.json").exists()
    folder = fit_latent_prior(model_uri, uri, manifest_path, folder, progress=logger.info, kind=kind,
                              bandwidth_scale=scale)
    logger.info("%s latent prior of %s (run %s) %s: %s", kind, model_uri, run_id, "found" if found else "fitted",
                folder)
    return str(folder)


@task(task_run_name="feasibility-study[{model_uri}]", cache_policy=NO_CACHE)
def feasibility_study(model_uri: str, manifest_path: str, settings: dict[str, Any], study: dict[str, Any],
                      data_root: str, out_dir: str, recogniser_dir: str | None = None,
                      latent_prior_dirs: dict[str, str] | None = None) -> dict[str, Any]:
    """Every task from test posteriors and the prior, repair off and on, at each pen compliance;
    logs the rate per task and source, writes the bag of the feasible ones (generation/study.py);
    with a recogniser, the generation-quality table too, logged in the model's MLflow run."""
    from trajectory_lib.evaluation.generation_quality import summary
    from trajectory_lib.generation.quality import log_quality

    logger = get_run_logger()
    catalog = Catalog.load(data_root)
    uri = registry_uri(catalog)
    result = study_for_robot(model_uri, uri, manifest_path, GenerateConfig.from_dict(settings),
                             StudySettings(**study), out_dir, catalog.path("metric_tables", table="feasibility"),
                             progress=lambda k, n, what: logger.info("feasibility study: %d/%d %s", k, n, what),
                             recogniser_dir=recogniser_dir,
                             quality_path=catalog.path("metric_tables", table="generation_quality"),
                             latent_prior_dirs=latent_prior_dirs)
    logger.info("feasibility (rate per task and source):\n%s", rate_table(result["rows"]).to_string(index=False))
    logger.info("%d feasible drawings exported to %s", result["n_exported"], result["bag"])
    if result["quality"]:
        logger.info("generation quality (all tasks):\n%s", summary(result["quality"]).to_string(index=False))
        log_quality(uri, result["model"]["run_id"], result["quality"][0]["dataset_version"], result["quality"],
                    [result["quality_table"], result["figures"]["samples"]])
    return result


@task(task_run_name="export-ros[{split}]", cache_policy=NO_CACHE)
def export_ros(manifest_path: str, split: str, settings: dict[str, Any], out_dir: str, limit: int | None = None
               ) -> dict[str, Any]:
    result = export_dataset(manifest_path, split, out_dir, GenerateConfig.from_dict(settings), limit)
    get_run_logger().info("exported %d %s trajectories of dataset %s to %s", result["n"], split,
                          result["dataset_version"], result["bag"])
    return result
