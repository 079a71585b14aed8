"""Evaluation in two steps the flow runs as tasks: score each model into a *part*, then publish.

``evaluate_part`` (one model, cacheable by run id + dataset + settings) writes into its part folder::

    model.json             the model's identity and training budget (schema metadata of the tables)
    pose_steps.parquet     \\
    paths.parquet           > rows of this model only, schemas of metrics/tables.py
    reconstruction.parquet /
    figures.npz            the first command of each task (commanded and generated), the
                           latent interpolation: what the figures draw
    samples.h5             with ``dump``: every sample (evaluation/dump.py)
    refined/               with ``refine_steps`` > 0, a CVAE's second part: the same files for the
                           family ``<family>+refined``, its posterior means refined per command
                           (model/inference.py); same run id, its metrics logged as eval_refined_*
    task-mean/             a pca baseline's second part: the family ``task-mean``, the train
                           split's mean trajectory of the task whatever the input (latent 0;
                           model/pca.py TaskMeanModel); the pca run's, logged as eval_task_mean_*

``publish`` concatenates the parts of every model into the tables (metrics/tables.py), keeping
the published rows of other families scored on the same dataset with the same settings, draws
the figures and returns the summary. Models are loaded through the registry only
(``models:/...`` or ``runs:/...``, model/registry.py), which checks the task list.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from trajectory_lib.dataset.versions import pinned
from trajectory_lib.evaluation.commands import CommandSet, choose_commands
from trajectory_lib.evaluation.config import EvalConfig
from trajectory_lib.evaluation.study import ModelEvaluation, evaluate_model
from trajectory_lib.metrics import tables

PART_TABLES = ("pose_steps", "paths", "reconstruction")
REFINED = "refined"  # the sub-folder of a part with the refined family's part
REFINED_SUFFIX = "+refined"  # its family and recipe: the model's, with refined posterior means
TASK_MEAN = "task-mean"  # a pca baseline's second part: the per-task mean trajectory (no code), its family and recipe


@dataclass(frozen=True)
class ModelRef:
    model_uri: str  # models:/cvae-latent64@champion, models:/name/3 or runs:/<id>
    family: str | None = None
    latent: int | None = None
    recipe: str | None = None


def resolve_models(latents: list[int], recipes: list[str], uri: str, model_uri: str | None = None,
                   data_format: str = "simplified") -> tuple[list[ModelRef], list[str]]:
    """The champions of the requested families (or the one ``model_uri``); and the families
    that have no champion."""
    from trajectory_lib.model.promotion import champion_or_none
    from trajectory_lib.model.registry import model_name

    if model_uri:
        return [ModelRef(model_uri)], []
    found, missing = [], []
    for recipe in recipes:
        for k in latents:
            name = model_name(k, recipe, data_format)
            if champion_or_none(k, recipe, uri, data_format) is None:
                missing.append(name)
            else:
                found.append(ModelRef(f"models:/{name}@champion", name, k, recipe))
    return found, missing


def model_info(model_uri: str, uri: str, meta: dict[str, Any], manifest: dict[str, Any]) -> dict[str, Any]:
    """Identity and training budget of a loaded model (registry version, run tags, sidecar)."""
    from trajectory_lib.model.checkpoint import PCA_FORMAT
    from trajectory_lib.model.registry import mlflow_client, model_name

    client = mlflow_client(uri)
    run = client.get_run(meta["run_id"])
    latent = int(meta["model_config"]["latent"])
    # sidecars before recipes: the loss kind, which was the family's name (paper | task-space)
    recipe = meta.get("recipe") or ("pca" if meta["format"] == PCA_FORMAT else meta["loss_config"]["kind"])
    family = run.data.tags.get("model_family") or model_name(latent, recipe)
    versions = [int(v.version) for v in client.search_model_versions(f"run_id='{meta['run_id']}'")]
    trained_on = meta["dataset_version"]
    counts = manifest["counts"]["train"] if trained_on == manifest["dataset_version"] else None
    return {"model": family, "model_version": max(versions) if versions else None, "run_id": meta["run_id"],
            "model_uri": model_uri, "latent": latent, "recipe": recipe, "trained_on": trained_on,
            "best_epoch": int(meta.get("epoch", 0)), "best_val_loss": float(meta.get("val_loss", float("nan"))),
            "epochs_run": int(run.data.metrics.get("epochs_run", 0)) or _epochs_run(client, meta["run_id"]),
            "epoch_budget": int(meta.get("train_config", {}).get("epochs", 0)),
            "best_step": int(meta.get("step", 0)), "step_budget": int(meta.get("train_config", {}).get("max_steps", 0)),
            "stopped_early": run.data.tags.get("stopped_early") == "True",
            "train_trajectories": sum(counts.values()) if counts else None}


def _epochs_run(client: Any, run_id: str) -> int:
    return len(client.get_metric_history(run_id, "val_total"))


def command_sets(manifest_path: str | os.PathLike[str], cfg: EvalConfig) -> dict[str, CommandSet]:
    out = {cfg.split: choose_commands(manifest_path, cfg.split, cfg.commands_per_task)}
    if cfg.compare_split and cfg.compare_split != cfg.split:
        out[cfg.compare_split] = choose_commands(manifest_path, cfg.compare_split, cfg.commands_per_task)
    return out


def path_accuracy_score(model_uri: str, uri: str, manifest_path: str | os.PathLike[str], cfg: EvalConfig,
                        split: str = "val") -> tuple[float, dict[str, Any]]:
    """Mean path accuracy (cm, time-step pairing, clean input) over the command paths of
    ``split``: the promotion score (model/promotion.py). Returns (score, details)."""
    from dataclasses import replace

    from trajectory_lib.model.registry import load_model

    model, _ = load_model(model_uri, uri, manifest_path=manifest_path)
    c = replace(cfg, split=split, compare_split=None, conditions=("clean",))
    ev = evaluate_model(model, {}, {split: choose_commands(manifest_path, split, c.commands_per_task)}, c, extras=False)
    acc = float(np.mean(ev.paths["path_accuracy_cm"]))
    return acc, {"split": split, "commands": int(len(ev.paths["path_accuracy_cm"])),
                 "path_repeatability_cm": float(np.mean(ev.paths["path_repeatability_cm"]))}


def evaluate_part(model_uri: str, uri: str, manifest_path: str | os.PathLike[str], cfg: EvalConfig,
                  part_dir: str | os.PathLike[str], dump: bool = False, log_to_run: bool = True) -> Path:
    """Score one registered model; write its part folder (module docstring). With
    ``cfg.refine_steps`` > 0 a CVAE is scored a second time with refined posterior means
    (model/inference.py), as the family ``<family>+refined`` in ``<part>/refined``
    (``parts_of`` lists both)."""
    from trajectory_lib.model.checkpoint import PCA_FORMAT
    from trajectory_lib.model.config import loss_from_dict
    from trajectory_lib.model.inference import Refinement
    from trajectory_lib.model.registry import load_model

    with pinned(manifest_path) as manifest_path:  # the version stays whole while it is read
        manifest = json.loads(Path(manifest_path).read_text())
        model, meta = load_model(model_uri, uri, manifest_path=manifest_path)
        info = model_info(model_uri, uri, meta, manifest)
        sets = command_sets(manifest_path, cfg)
        part = Path(part_dir)
        for sub in (REFINED, TASK_MEAN):  # a part is rewritten whole
            shutil.rmtree(part / sub, ignore_errors=True)
        runs = [(part, info, None, model)]
        if cfg.refine_steps > 0 and meta["format"] != PCA_FORMAT:
            refined = {**info, "model": f"{info['model']}{REFINED_SUFFIX}", "recipe": f"{info['recipe']}{REFINED_SUFFIX}",
                       "inference": f"refined: {cfg.refine_steps} Adam steps at {cfg.refine_learning_rate}"}
            runs.append((part / REFINED, refined,
                         (loss_from_dict(meta["loss_config"]), Refinement(cfg.refine_steps, cfg.refine_learning_rate)),
                         model))
        if meta["format"] == PCA_FORMAT:
            from trajectory_lib.model.pca import TaskMeanModel

            mean = {**info, "model": TASK_MEAN, "recipe": TASK_MEAN, "latent": 0,
                    "inference": "the train split's mean trajectory of the task (no code)"}
            runs.append((part / TASK_MEAN, mean, None, TaskMeanModel(model)))
        for where, who, refinement, scored in runs:
            ev = evaluate_model(scored, who, sets, cfg, keep_samples=dump, refinement=refinement)
            _write_part(where, ev, who, sets[cfg.split], cfg, manifest["dataset_version"], dump)
            if log_to_run:
                prefix = "eval_refined" if refinement else "eval_task_mean" if who["model"] == TASK_MEAN else "eval"
                log_metrics(who["run_id"], uri, ev, manifest["dataset_version"], prefix=prefix)
        if log_to_run:  # what the run's eval_refined_* metrics are, or that this evaluation had none
            from trajectory_lib.model.registry import mlflow_client

            mlflow_client(uri).set_tag(info["run_id"], "eval.refine",
                                       refined["inference"] if any(r[2] for r in runs) else "off")
        return part


def parts_of(part: str | os.PathLike[str]) -> list[Path]:
    """A part folder and, where it has them, its refined and task-mean families' (``evaluate_part``)."""
    part = Path(part)
    return [part] + [part / sub for sub in (REFINED, TASK_MEAN) if (part / sub / "model.json").exists()]


def _write_part(part: Path, ev: ModelEvaluation, info: dict[str, Any], cs: CommandSet, cfg: EvalConfig,
                dataset_version: str, dump: bool) -> None:
    part.mkdir(parents=True, exist_ok=True)
    keys = {k: info[k] for k in ("model", "model_version", "run_id", "latent", "recipe")}
    meta_tables = {"models": [info], "dataset_version": dataset_version, "settings": cfg.to_dict()}
    for name in PART_TABLES:
        cols = getattr(ev, name)
        df = pd.DataFrame({**{k: [v] * len(next(iter(cols.values()))) for k, v in keys.items()}, **cols})
        tables.write_table(df, name, part / f"{name}.parquet", meta_tables)
    _save_figure_data(ev, cs, cfg, part / "figures.npz")
    if dump:
        from trajectory_lib.evaluation.dump import write_samples

        write_samples(part / "samples.h5", info["model"], keys, ev.samples, dataset_version, cfg.to_dict())
    (part / "model.json").write_text(json.dumps(info, indent=2))


def _save_figure_data(ev: ModelEvaluation, cs: CommandSet, cfg: EvalConfig, out: Path) -> None:
    """What the figures draw: the first command of each task (clean, main split) with its
    attained paths, and the latent interpolation."""
    first = np.array([np.nonzero(cs.label == k)[0][0] for k in range(len(cs.tasks)) if (cs.label == k).any()])
    data = ev.figure_samples
    np.savez(out, label=cs.label[first], command_tip=data["command_tip"][first], path_tip=data["path_tip"][first],
             command_joints=data["command_joints"][first], path_joints=data["path_joints"][first],
             world_T_canvas=cs.world_T_canvas, interp_alpha=ev.interpolation["alpha"],
             interp_label=ev.interpolation["label"], interp_tip=ev.interpolation["tip"],
             tasks=np.array(cs.tasks))


def log_metrics(run_id: str, uri: str, ev: ModelEvaluation, dataset_version: str, prefix: str = "eval") -> None:
    """Means over the command paths per split x condition, on the model's own MLflow run, as
    ``{prefix}_{split}_{condition}_{metric}``."""
    import time

    from mlflow.entities import Metric

    from trajectory_lib.model.registry import mlflow_client

    df = pd.DataFrame(ev.paths)
    now = int(time.time() * 1000)
    metrics = []
    for (split, condition), g in df.groupby(["split", "condition"]):
        for col in ("path_accuracy_cm", "path_repeatability_cm", "path_accuracy_geometric_cm",
                    "path_repeatability_geometric_cm"):
            v = float(g[col].mean())
            if np.isfinite(v):
                metrics.append(Metric(f"{prefix}_{split}_{condition}_{col}", v, now, 0))
    client = mlflow_client(uri)
    client.log_batch(run_id, metrics=metrics)
    client.set_tag(run_id, "eval.dataset_version", dataset_version)


def publish(parts: list[str | os.PathLike[str]], table_path: Callable[[str], Path], figure_path: Callable[[str], Path],
            dump_path: str | os.PathLike[str] | None = None, figures: bool = True) -> dict[str, Any]:
    """Every table and (unless ``figures=False``) figure from the models' parts; returns
    {tables, figures, dataset_version, dump}."""
    parts = [Path(p) for p in parts]
    infos = [json.loads((p / "model.json").read_text()) for p in parts]
    firsts = {info["model"]: i for i, info in reversed(list(enumerate(infos)))}  # task-mean: once, the first pca's
    parts, infos = [parts[i] for i in sorted(firsts.values())], [infos[i] for i in sorted(firsts.values())]
    meta0 = tables.read_metadata(parts[0] / "paths.parquet")
    meta = {"models": infos, "dataset_version": meta0["dataset_version"], "settings": meta0["settings"]}
    frames = {n: pd.concat([pd.read_parquet(p / f"{n}.parquet") for p in parts], ignore_index=True) for n in PART_TABLES}
    own = infos  # the parts' own models, in the parts' order (the figures pair them)
    frames, infos = _keep_previous(frames, infos, meta, table_path)
    meta["models"] = infos
    budgets = pd.DataFrame([{k: i[k] for k in ("run_id", "best_epoch", "epochs_run", "epoch_budget", "stopped_early",
                                               "train_trajectories", "best_val_loss")} for i in infos]
                           ).drop_duplicates("run_id")  # a refined family shares its model's run
    t2 = tables.summarise(frames["paths"], budgets)
    settings = EvalConfig.from_dict(meta["settings"])
    frames.update(table2=t2, robustness=tables.robustness(t2), loss_comparison=tables.loss_comparison(t2),
                  train_vs_test=tables.train_vs_test(t2, settings.split, settings.compare_split),
                  noise_sweep=tables.noise_sweep(frames["paths"], settings.split, settings.noise_of))
    written = {n: str(tables.write_table(df, n, table_path(n), meta)) for n, df in frames.items()}
    drawn = _figures(parts, own, t2, frames["noise_sweep"], figure_path, settings.split) if figures else {}
    if dump_path:
        from trajectory_lib.evaluation.dump import copy_models

        tmp = Path(dump_path).with_name(f".{Path(dump_path).name}.tmp")
        tmp.unlink(missing_ok=True)
        for p in parts:
            copy_models(p / "samples.h5", tmp)
        os.replace(tmp, dump_path)  # the previous dump stays whole until the new one is
    return {"tables": written, "figures": drawn, "dataset_version": meta["dataset_version"],
            "dump": str(dump_path) if dump_path else None}


def log_evaluation(published: dict[str, Any], parts: list[str | os.PathLike[str]], uri: str) -> dict[str, list[str]]:
    """Each evaluated model's share of a published evaluation, as artifacts of its own MLflow run
    under ``evaluation/<dataset_version>/``: its rows of every table (Parquet, the tables'
    schemas and metadata), its figures and the shared bar chart, and ``settings.json`` (the
    evaluation settings, the dataset version, the model's identity). A re-evaluation on the same
    dataset replaces them. Returns {run_id: [artifact paths]}."""
    import tempfile

    from trajectory_lib.model.registry import mlflow_client

    client = mlflow_client(uri)
    version = published["dataset_version"]
    logged: dict[str, list[str]] = {}
    by_run: dict[str, list[dict[str, Any]]] = {}  # a CVAE's run holds its refined family too
    for part in parts:
        info = json.loads((Path(part) / "model.json").read_text())
        by_run.setdefault(info["run_id"], []).append(info)
    for run_id, infos in by_run.items():
        names = [i["model"] for i in infos]
        with tempfile.TemporaryDirectory(prefix="evaluation-artifacts-") as tmp:
            out = Path(tmp)
            meta: dict[str, Any] = {}
            for table, path in published["tables"].items():
                df = pd.read_parquet(path)
                if "run_id" in df.columns:
                    df = df[df.run_id == run_id]
                meta = tables.read_metadata(path)
                tables.write_table(df.reset_index(drop=True), table, out / f"{table}.parquet",
                                   {**meta, "models": infos})
            for key, fig in published["figures"].items():
                if key == "eval_bars" or any(key.endswith(f"_{name}") for name in names):
                    (out / Path(fig).name).write_bytes(Path(fig).read_bytes())
            (out / "settings.json").write_text(json.dumps({"dataset_version": version, "model": infos[0],
                                                           "families": names, "settings": meta.get("settings")},
                                                          indent=2))
            client.log_artifacts(run_id, str(out), f"evaluation/{version}")
            logged[run_id] = sorted(f"evaluation/{version}/{p.name}" for p in out.iterdir())
    return logged


def _keep_previous(frames: dict[str, pd.DataFrame], infos: list[dict[str, Any]], meta: dict[str, Any],
                   table_path: Callable[[str], Path]) -> tuple[dict[str, pd.DataFrame], list[dict[str, Any]]]:
    """The published tables' rows of *other* model families, when they were scored on the same
    dataset with the same settings: evaluating one family does not drop the others. A family
    scored now replaces its old rows (its champion may have moved); another dataset or other
    settings replace everything."""
    old_path = table_path("paths")
    if not old_path.exists():
        return frames, infos
    try:
        old_meta = tables.read_metadata(old_path)
    except (KeyError, ValueError, OSError):  # not ours, or unreadable: replaced
        return frames, infos
    if old_meta.get("dataset_version") != meta["dataset_version"] or old_meta.get("settings") != meta["settings"]:
        return frames, infos
    now = {i["model"] for i in infos}
    kept = [i for i in old_meta.get("models", []) if i["model"] not in now]
    if not kept:
        return frames, infos
    runs = {i["run_id"] for i in kept}
    out = {}
    for n, df in frames.items():
        old = pd.read_parquet(table_path(n))
        out[n] = pd.concat([old[old.run_id.isin(runs) & ~old.model.isin(now)], df], ignore_index=True)
    return out, kept + infos


def _figures(parts: list[Path], infos: list[dict[str, Any]], t2: pd.DataFrame, sweep: pd.DataFrame,
             figure_path: Callable[[str], Path], split: str) -> dict[str, str]:
    from trajectory_lib.evaluation import plots

    # the bars of the split the command paths came from (evaluate --split): test by default
    out = {"eval_bars": str(plots.accuracy_bars(t2, figure_path("eval_bars"), split))}
    if len(sweep):
        out["eval_noise_sweep"] = str(plots.noise_sweep(sweep, figure_path("eval_noise_sweep")))
    for p, info in zip(parts, infos):
        d = dict(np.load(p / "figures.npz"))
        tasks = [str(t) for t in d["tasks"]]
        name = info["model"]
        title = f"{name} v{info['model_version']}"
        out[f"eval_paths_{name}"] = str(plots.paths_on_canvas(d, tasks, d["world_T_canvas"], title,
                                                               figure_path(f"eval_paths_{name}")))
        out[f"eval_joints_{name}"] = str(plots.joints_vs_command(d, tasks, title, figure_path(f"eval_joints_{name}")))
        interp = {"alpha": d["interp_alpha"], "label": d["interp_label"], "tip": d["interp_tip"]}
        if not len(interp["label"]):  # no task had two command paths
            continue
        out[f"eval_interpolation_{name}"] = str(plots.interpolation_strip(
            interp, tasks, d["world_T_canvas"], f"{title}: latent interpolation", figure_path(f"eval_interpolation_{name}")))
    return out
