"""The evaluation's Parquet tables (``metric_tables`` in the catalog): explicit pyarrow schemas.

This module owns the format. Every table is one Parquet file readable by pandas or pyarrow
alone. Units are in the column names (``_cm``, ``_rad``) and in each field's metadata
(``unit``, ``description``). The schema metadata (key ``trajectory_lib``, JSON) holds the
evaluated models (family, registry version, MLflow run id, training budget), the dataset version
and the evaluation settings.

Tables::

    pose_steps        one row per model x split x condition x command x step: the pose
                      characteristics over pose_samples posterior samples (ISO 9283 7.2)
    paths             one row per model x split x condition x command: path characteristics over
                      path_samples attained paths, time-step (the paper) and geometric (ISO 8.2)
                      pairing
    table2            the paper's Table 2 and more: mean and std over the command paths of each
                      task x model x split x condition, with the model's training budget
    reconstruction    one row per model x split x command: decoded from z = mu and from sampled z
    robustness        table2's rows for the noisy inputs beside the clean ones (deltas)
    noise_sweep       per model x noise kind x level: path characteristics over every command
                      path of the main split (level 0 = the clean input, in each kind's curve)
    loss_comparison   per task x latent: the paper recipe vs task-space (where both exist)
    train_vs_test     per task x model: the summary on the compare split's (train) vs the main
                      split's (test) command paths

Key columns (every table): model (registered family, e.g. cvae-latent64), model_version
(registry version), run_id, latent, recipe (model/config.py; pca: the linear baseline).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

META_KEY = b"trajectory_lib"
FORMAT = "trajectory_lib.metrics/1"


def _f(name: str, type_: pa.DataType, unit: str = "", description: str = "") -> pa.Field:
    return pa.field(name, type_, metadata={"unit": unit, "description": description})


MODEL_KEYS = [_f("model", pa.string(), "", "registered model family"),
              _f("model_version", pa.int32(), "", "registry version"), _f("run_id", pa.string(), "", "MLflow run"),
              _f("latent", pa.int16(), "", "latent size k"), _f("recipe", pa.string(), "", "training recipe: paper | task-space | fit | pca (the linear baseline) | ...; <recipe>+refined: that model with refined posterior means (model/inference.py)")]
COMMAND_KEYS = [_f("split", pa.string(), "", "where the command paths come from"),
                _f("condition", pa.string(), "", "clean | gaussian | uniform input noise"),
                _f("task", pa.string(), "", "category"), _f("label", pa.int16(), "", "index in the task list"),
                _f("command", pa.int16(), "", "rank of the command path within its task"),
                _f("key_id", pa.string(), "", "Quick, Draw! drawing id")]
_CM, _RAD = "cm", "rad"


def _cols(*names_units: tuple[str, str, str]) -> list[pa.Field]:
    return [_f(n, pa.float64(), u, d) for n, u, d in names_units]


POSE_STEPS = pa.schema(MODEL_KEYS + COMMAND_KEYS + [
    _f("step", pa.int16(), "", "time step 0..511"), _f("pen_down", pa.bool_(), "", "the command's pen state"),
    *_cols(("ap_p_cm", _CM, "pose accuracy AP_p, ISO 9283 7.2.1 (paper eq. 5)"),
           ("rp_l_cm", _CM, "pose repeatability RP_l = mean l + 3 S_l, ISO 9283 7.2.2 (paper eq. 8)"),
           ("ap_beta_rad", _RAD, "orientation accuracy AP_beta (signed), ISO 9283 7.2.1 (paper eq. 6)"),
           ("ap_gamma_rad", _RAD, "orientation accuracy AP_gamma (signed), ISO 9283 7.2.1 (paper eq. 7)"),
           ("rp_beta_rad", _RAD, "orientation repeatability 3 S_beta, ISO 9283 7.2.2"),
           ("rp_gamma_rad", _RAD, "orientation repeatability 3 S_gamma, ISO 9283 7.2.2"))])

PATHS = pa.schema(MODEL_KEYS + COMMAND_KEYS + [
    *_cols(("path_accuracy_cm", _CM, "max over steps of AP_p, time-step pairing (paper 4.3)"),
           ("path_repeatability_cm", _CM, "max over steps of RP_l, time-step pairing (paper 4.3)"),
           ("path_accuracy_pen_down_cm", _CM, "the same over the command's pen-down steps only"),
           ("path_repeatability_pen_down_cm", _CM, "the same over the command's pen-down steps only"),
           ("mean_pose_accuracy_cm", _CM, "mean over steps of AP_p"),
           ("path_ap_beta_rad", _RAD, "max over steps of |AP_beta|"), ("path_ap_gamma_rad", _RAD, "max over steps of |AP_gamma|"),
           ("path_rp_beta_rad", _RAD, "max over steps of RP_beta"), ("path_rp_gamma_rad", _RAD, "max over steps of RP_gamma"),
           ("path_accuracy_geometric_cm", _CM, "AT_p, geometric pairing in normal planes (ISO 9283 8.2); null off the clean main split"),
           ("path_repeatability_geometric_cm", _CM, "RT_p, geometric pairing (ISO 9283 8.3); null off the clean main split"),
           ("geometric_time_step_fraction", "", "share of the (attained path, plane) pairs without a crossing (paired by time step)")),
    _f("worst_step", pa.int16(), "", "step of the largest AP_p")])

RECONSTRUCTION = pa.schema(MODEL_KEYS + [f for f in COMMAND_KEYS if f.name != "condition"] + [
    *_cols(("joint_mae_normalised", "", "mean |x_hat - x| over 512 x 7, decoded from z = mu (the paper's MAE per element)"),
           ("joint_mae_rad", _RAD, "the same in radians"),
           ("tip_error_mean_cm", _CM, "mean pen-tip distance to the command, from z = mu"),
           ("tip_error_max_cm", _CM, "max pen-tip distance to the command, from z = mu"),
           ("sampled_tip_error_mean_cm", _CM, "mean pen-tip distance, sampled z (path samples)"),
           ("sampled_tip_error_max_cm", _CM, "max over steps, averaged over the sampled paths"))])

SUMMARY_METRICS = ("path_accuracy_cm", "path_repeatability_cm", "path_accuracy_geometric_cm",
                   "path_repeatability_geometric_cm", "path_accuracy_pen_down_cm", "path_repeatability_pen_down_cm",
                   "path_ap_beta_rad", "path_ap_gamma_rad", "path_rp_beta_rad", "path_rp_gamma_rad")
BUDGET = [_f("best_epoch", pa.int32(), "", "early-stopping epoch of the training"),
          _f("epochs_run", pa.int32(), "", "epochs trained"), _f("epoch_budget", pa.int32(), "", "epochs allowed"),
          _f("stopped_early", pa.bool_(), "", "early stopping ended the training"),
          _f("train_trajectories", pa.int64(), "", "training-split size of the model's dataset"),
          _f("best_val_loss", pa.float64(), "", "validation loss at the early-stopping epoch")]


def _summary_fields(prefix: str = "") -> list[pa.Field]:
    out = []
    for m in SUMMARY_METRICS:
        unit = _CM if m.endswith("_cm") else _RAD
        out += [_f(f"{prefix}{m}_mean", pa.float64(), unit, f"mean over the command paths of {m}"),
                _f(f"{prefix}{m}_std", pa.float64(), unit, f"sample std (n - 1) over the command paths of {m}")]
    return out


TABLE2 = pa.schema(MODEL_KEYS + [f for f in COMMAND_KEYS if f.name in ("split", "condition", "task", "label")]
                   + [_f("n_commands", pa.int32(), "", "command paths")] + _summary_fields() + BUDGET)
ROBUSTNESS = pa.schema(
    [f for f in TABLE2 if f.name in ("model", "model_version", "run_id", "latent", "recipe", "split", "condition", "task", "label")]
    + [_f("clean_path_accuracy_cm_mean", pa.float64(), _CM, "the same model and task on the clean input"),
       _f("path_accuracy_cm_mean", pa.float64(), _CM, "with the condition's input noise"),
       _f("delta_path_accuracy_cm", pa.float64(), _CM, "noisy - clean"),
       _f("clean_path_repeatability_cm_mean", pa.float64(), _CM, "clean input"),
       _f("path_repeatability_cm_mean", pa.float64(), _CM, "with the condition's input noise"),
       _f("delta_path_repeatability_cm", pa.float64(), _CM, "noisy - clean")])
LOSS_COMPARISON = pa.schema(
    [_f("latent", pa.int16()), _f("split", pa.string()), _f("task", pa.string()), _f("label", pa.int16())]
    + [_f(f"{loss}_{m}_mean", pa.float64(), _CM, f"{m} mean, {loss} loss")
       for loss in ("paper", "task_space") for m in ("path_accuracy_cm", "path_repeatability_cm")]
    + [_f("paper_model_version", pa.int32()), _f("task_space_model_version", pa.int32())])
TRAIN_VS_TEST = pa.schema(
    [f for f in TABLE2 if f.name in ("model", "model_version", "run_id", "latent", "recipe", "task", "label")]
    + [_f("main_split", pa.string(), "", "the evaluation's split (default test)"),
       _f("compare_split", pa.string(), "", "the split it is compared with (default train)")]
    + [_f(f"{s}_{m}_mean", pa.float64(), _CM, f"{m} mean on the {s} split's command paths")
       for s in ("compare", "main") for m in ("path_accuracy_cm", "path_repeatability_cm")])

NOISE_SWEEP = pa.schema(
    MODEL_KEYS + [_f("split", pa.string(), "", "where the command paths come from"),
                  _f("noise", pa.string(), "", "gaussian | uniform, added to the normalised command"),
                  _f("level", pa.float64(), "", "the Gaussian's variance or the uniform's peak, normalised joint units; 0 = clean"),
                  _f("condition", pa.string(), "", "the rows' condition in paths / table2"),
                  _f("n_commands", pa.int32(), "", "command paths (every task)")]
    + _cols(("path_accuracy_cm_mean", _CM, "mean over the command paths of the path accuracy (time-step pairing)"),
            ("path_accuracy_cm_std", _CM, "sample std over the command paths"),
            ("path_repeatability_cm_mean", _CM, "mean over the command paths of the path repeatability")))

SCHEMAS: dict[str, pa.Schema] = {"pose_steps": POSE_STEPS, "paths": PATHS, "table2": TABLE2,
                                 "reconstruction": RECONSTRUCTION, "robustness": ROBUSTNESS,
                                 "loss_comparison": LOSS_COMPARISON, "train_vs_test": TRAIN_VS_TEST,
                                 "noise_sweep": NOISE_SWEEP}


def summarise(paths: pd.DataFrame, budgets: pd.DataFrame) -> pd.DataFrame:
    """table2: mean and std over the command paths per model x split x condition x task."""
    keys = ["model", "model_version", "run_id", "latent", "recipe", "split", "condition", "task", "label"]
    g = paths.groupby(keys, sort=False, dropna=False)[list(SUMMARY_METRICS)]  # an unregistered run: no version
    mean, std = g.mean().add_suffix("_mean"), g.std(ddof=1).add_suffix("_std")
    out = pd.concat([g.size().rename("n_commands"), mean, std], axis=1).reset_index()
    return out.merge(budgets, on="run_id", how="left")


def robustness(table2: pd.DataFrame) -> pd.DataFrame:
    keys = ["model", "model_version", "run_id", "latent", "recipe", "split", "task", "label"]
    clean = table2[table2.condition == "clean"][keys + ["path_accuracy_cm_mean", "path_repeatability_cm_mean"]]
    clean = clean.rename(columns={"path_accuracy_cm_mean": "clean_path_accuracy_cm_mean",
                                  "path_repeatability_cm_mean": "clean_path_repeatability_cm_mean"})
    noisy = table2[table2.condition != "clean"][keys + ["condition", "path_accuracy_cm_mean", "path_repeatability_cm_mean"]]
    out = noisy.merge(clean, on=keys)
    out["delta_path_accuracy_cm"] = out.path_accuracy_cm_mean - out.clean_path_accuracy_cm_mean
    out["delta_path_repeatability_cm"] = out.path_repeatability_cm_mean - out.clean_path_repeatability_cm_mean
    return out


def noise_sweep(paths: pd.DataFrame, split: str, noise_of: Any) -> pd.DataFrame:
    """The noise sweep from the per-command path rows of ``split``: ``noise_of(condition)`` ->
    (kind, level) (evaluation/config.py EvalConfig.noise_of); the clean rows open both kinds'
    curves at level 0."""
    keys = ["model", "model_version", "run_id", "latent", "recipe"]
    p = paths[paths.split == split]
    kinds = {c: noise_of(c) for c in p.condition.unique()}
    rows = []
    for kind in sorted({k for k, _ in kinds.values() if k != "none"}):
        for c, (k, level) in kinds.items():
            if k not in ("none", kind):
                continue
            g = p[p.condition == c].groupby(keys, sort=False, dropna=False)
            df = pd.concat([g.size().rename("n_commands"),
                            g.path_accuracy_cm.mean().rename("path_accuracy_cm_mean"),
                            g.path_accuracy_cm.std(ddof=1).rename("path_accuracy_cm_std"),
                            g.path_repeatability_cm.mean().rename("path_repeatability_cm_mean")], axis=1).reset_index()
            rows.append(df.assign(split=split, noise=kind, level=float(level), condition=c))
    if not rows:
        return pd.DataFrame({f.name: pd.Series(dtype=object) for f in NOISE_SWEEP})
    return pd.concat(rows, ignore_index=True).sort_values(["model", "noise", "level"], ignore_index=True)


def loss_comparison(table2: pd.DataFrame) -> pd.DataFrame:
    t = table2[table2.condition == "clean"]
    keys = ["latent", "split", "task", "label"]
    cols = ["path_accuracy_cm_mean", "path_repeatability_cm_mean", "model_version"]
    paper = t[t.recipe == "paper"][keys + cols]
    ts = t[t.recipe == "task-space"][keys + cols]
    out = paper.merge(ts, on=keys, suffixes=("_paper", "_ts"))
    return pd.DataFrame({**{k: out[k] for k in keys},
                         "paper_path_accuracy_cm_mean": out.path_accuracy_cm_mean_paper,
                         "paper_path_repeatability_cm_mean": out.path_repeatability_cm_mean_paper,
                         "task_space_path_accuracy_cm_mean": out.path_accuracy_cm_mean_ts,
                         "task_space_path_repeatability_cm_mean": out.path_repeatability_cm_mean_ts,
                         "paper_model_version": out.model_version_paper,
                         "task_space_model_version": out.model_version_ts})


def train_vs_test(table2: pd.DataFrame, main: str = "test", compare: str | None = "train") -> pd.DataFrame:
    """The summary on the main split's command paths beside the compare split's (fitting vs
    generalisation); empty when there is no compare split."""
    keys = ["model", "model_version", "run_id", "latent", "recipe", "task", "label"]
    t = table2[table2.condition == "clean"]
    parts = []
    for role, s in (("compare", compare), ("main", main)):
        p = t[t.split == s][keys + ["path_accuracy_cm_mean", "path_repeatability_cm_mean"]]
        parts.append(p.rename(columns={"path_accuracy_cm_mean": f"{role}_path_accuracy_cm_mean",
                                       "path_repeatability_cm_mean": f"{role}_path_repeatability_cm_mean"}))
    out = parts[0].merge(parts[1], on=keys)
    out.insert(len(keys), "main_split", main)
    out.insert(len(keys) + 1, "compare_split", compare or "")
    return out


def write_table(df: pd.DataFrame, name: str, path: str | os.PathLike[str], metadata: dict[str, Any]) -> Path:
    """``df`` cast to ``SCHEMAS[name]`` (missing columns are an error) and written atomically."""
    schema = SCHEMAS[name]
    missing = [f.name for f in schema if f.name not in df.columns]
    if missing:
        raise ValueError(f"table {name}: missing columns {missing}")
    df = df[[f.name for f in schema]].replace([np.inf, -np.inf], np.nan)
    meta = {META_KEY: json.dumps({"format": FORMAT, "table": name, **metadata}, default=str).encode()}
    table = pa.Table.from_pandas(df, schema=schema, preserve_index=False).replace_schema_metadata(meta)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)
    return path


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``trajectory_lib`` schema metadata of a table (models, dataset, settings)."""
    return json.loads(pq.read_schema(path).metadata[META_KEY])
