"""Flows ``generate`` and ``export-ros``: model output and dataset trajectories as ROS 2 bags.

``generate`` (steps):
1. find the published dataset (verified) and the model: ``cvae-latent{k}@champion`` (or
   ``model_uri``), whose task list must be the dataset's;
2. generate ``n`` drawings of the task (prior, or posterior of ``from_test`` test drawings),
   check each in pybullet, time the feasible ones under the Panda's limits, write the bag, URDF,
   sidecar, table and figure, and merge the feasibility summary table.

``feasibility`` (``flow run generate --all-tasks``): the feasibility study of one model
(generation/study.py): every task, from test posteriors and the prior, as decoded and after
repair, at each pen compliance; the rates into ``metric_tables/feasibility.parquet``, a grid
figure per source and a bag of the feasible drawings. The main job ends with a small one.

``export-ros``: the trajectories of one dataset split, timed the same way, as a bag.
"""

from __future__ import annotations

from typing import Any

from prefect import flow

from flows import artifacts
from flows.train import published_manifest
from tasks.generate import export_ros, feasibility_study, generate_drawings, latent_prior, recogniser
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.core.config import ConfigError
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.study import LATENT_PRIORS, StudySettings
from trajectory_lib.model.config import LATENT_SIZES, default_recipe
from trajectory_lib.model.registry import data_format_of, model_name


def check_generate_args(task: str, n: int | None, latent: int | None, recipe: str | None, from_test: int | None,
                        seed: int | None, catalog: Catalog, prior: str | None = None) -> tuple[dict[str, Any], str]:
    """(settings, source label); ConfigError (one line) on a bad value."""
    if not task:
        raise ConfigError("task: give the category to draw (one of the dataset's tasks)")
    if from_test is not None and (not isinstance(from_test, int) or from_test < 1):
        raise ConfigError(f"from_test = {from_test!r}: must be an integer >= 1")
    settings = model_settings(n, latent, recipe, seed, catalog, prior)
    return settings, f"test{from_test}" if from_test else _prior_source(settings)


def _prior_source(settings: dict[str, Any]) -> str:
    """The source label of a --prior run: the latent prior's kind, or ``prior`` (the model's own)."""
    kind = GenerateConfig.from_dict(settings).prior
    return "prior" if kind == "model" else kind


def model_settings(n: int | None, latent: int | None, recipe: str | None, seed: int | None, catalog: Catalog,
                   prior: str | None = None) -> dict[str, Any]:
    """The catalog's generate settings with n and seed given; ConfigError on a bad latent or recipe."""
    if latent is not None and latent not in LATENT_SIZES:
        raise ConfigError(f"latent = {latent!r}: must be one of {list(LATENT_SIZES)}")
    from flows.train import recipe_names

    if recipe is not None and recipe not in recipe_names(catalog.train_defaults):
        raise ConfigError(f"recipe = {recipe!r}: must be one of {recipe_names(catalog.train_defaults)}")
    settings = {**catalog.generate_defaults, **({"n": n} if n is not None else {}),
                **({"seed": seed} if seed is not None else {}), **({"prior": prior} if prior is not None else {})}
    GenerateConfig.from_dict(settings)
    return settings


@flow(name="generate")
def generate(task: str = "apple", n: int | None = None, latent: int | None = None, recipe: str | None = None,
             model_uri: str | None = None, from_test: int | None = None, seed: int | None = None,
             out: str | None = None, format: str | None = None, data_root: str | None = None,
             prior: str | None = None) -> dict[str, Any]:
    """n drawings of ``task`` from the champion of ``latent`` x ``recipe`` (default 64, the catalog's recipe) or
    ``model_uri``, checked, timed and exported; returns the paths and the feasibility summary. Without
    ``from_test`` the codes come from ``prior`` (default: the catalog's ``generate.prior``, GenerateConfig)."""
    catalog = Catalog.load(data_root)
    settings, source = check_generate_args(task, n, latent, recipe, from_test, seed, catalog, prior)
    recipe = recipe or default_recipe(catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    name = model_name(latent or 64, recipe, data_format_of(manifest))
    uri = model_uri or f"models:/{name}@champion"
    family = name if not model_uri else model_uri.split("/")[1].split("@")[0]
    out_dir = out or str(catalog.path("generation_run", model=family, task=task.replace(" ", "_"), source=source,
                                      seed=settings.get("seed", 0)))
    kind = GenerateConfig.from_dict(settings).prior
    prior_dir = latent_prior(uri, str(manifest), str(catalog.data_root), kind) \
        if not from_test and kind != "model" else None
    result = generate_drawings(uri, str(manifest), task, settings, str(catalog.data_root), out_dir, from_test,
                               prior_dir)
    artifacts.generation(result["summaries"], data_format_of(manifest))
    return result


def check_study_args(n: int | None, sources: list[str] | None, compliance: list[float] | None,
                     quality_n: int | None = None) -> dict[str, Any]:
    """The study's settings (StudySettings fields); ConfigError (one line) on a bad value."""
    study = {k: v for k, v in (("n_per_task", n), ("sources", tuple(sources) if sources else None),
                               ("compliance_mm", tuple(float(c) for c in compliance) if compliance else None),
                               ("quality_n", quality_n))
             if v is not None}
    try:
        StudySettings(**study)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return study


@flow(name="feasibility")
def feasibility(n: int | None = None, latent: int | None = None, recipe: str | None = None,
                model_uri: str | None = None, sources: list[str] | None = None, compliance: list[float] | None = None,
                seed: int | None = None, out: str | None = None, format: str | None = None,
                data_root: str | None = None, quality_n: int | None = None) -> dict[str, Any]:
    """The feasibility study of ``cvae-latent{latent}`` x ``recipe`` (champion) or ``model_uri``: n drawings per task
    from each of ``sources`` (test posteriors, prior), as decoded and repaired, at each pen ``compliance`` (mm; the
    first is the catalog's and the exported one, then 8); and the generation-quality table of ``quality_n``
    drawings per task and source (default 64; 0: none), scored by the dataset version's recogniser."""
    catalog = Catalog.load(data_root)
    settings = model_settings(None, latent, recipe, seed, catalog)
    base = float(GenerateConfig.from_dict(settings).feasibility.pen_compliance_mm)
    study = check_study_args(n, sources or list(StudySettings().sources), compliance or sorted({base, 8.0}, key=lambda c: c != base),
                             quality_n)
    recipe = recipe or default_recipe(catalog.train_defaults)
    manifest = published_manifest(catalog, format)
    name = model_name(latent or 64, recipe, data_format_of(manifest))
    family = name if not model_uri else model_uri.split("/")[1].split("@")[0]
    uri = model_uri or f"models:/{family}@champion"
    out_dir = out or str(catalog.path("feasibility_study", model=family, seed=settings.get("seed", 0)))
    scorer = recogniser(str(manifest), str(catalog.data_root)) if StudySettings(**study).quality_n else None
    priors = {k: latent_prior(uri, str(manifest), str(catalog.data_root), k)
              for k in LATENT_PRIORS if k in study.get("sources", ())}
    result = feasibility_study(uri, str(manifest), settings, study, str(catalog.data_root), out_dir, scorer, priors)
    artifacts.feasibility_study(result, data_format_of(manifest))
    if result["quality"]:
        artifacts.generation_quality(result, data_format_of(manifest))
    return result


@flow(name="export-ros")
def export_ros_flow(split: str = "test", limit: int | None = None, out: str | None = None, format: str | None = None,
                    data_root: str | None = None) -> dict[str, Any]:
    catalog = Catalog.load(data_root)
    if split not in ("train", "val", "test"):
        raise ConfigError(f"split = {split!r}: must be train, val or test")
    manifest = published_manifest(catalog, format)
    import json

    version = json.loads(manifest.read_text())["dataset_version"]
    out_dir = out or str(catalog.path("ros_export", dataset_version=version, split=split))
    return export_ros(str(manifest), split, catalog.generate_defaults, out_dir, limit)
