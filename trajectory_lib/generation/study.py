"""Feasibility study of one model: every task, from test posteriors and from the prior, repair off
and on, at each pen compliance (SPEC 8; ``flow run generate --all-tasks``, the main job's last step).

Sources (generate.py): ``test`` (posteriors of the task's test drawings), ``prior`` (the model's p(z | y)) and
``aggregate`` (a Gaussian fitted to the task's train posteriors). For each task and source,
``n_per_task`` drawings are decoded once (generate.py, seeded per task
and source); each compliance setting checks them as decoded and after repair
(``make_robot_ready``). Results:

* SUMMARY rows (generation/outputs.py) per task x source x repair x compliance: rate, reasons,
  median TOPP-RA duration; merged into ``metric_tables/feasibility.parquet``;
* the export: the drawings feasible after repair at the catalog's compliance, from the first
  source, as one ROS 2 bag, and their per-drawing rows (``drawings.parquet``, PER_DRAWING);
* a figure per source: a grid of drawings, one row per task, green feasible, red with reasons;
* with a recogniser (evaluation/recogniser.py), the generation-quality table of every source
  (evaluation/generation_quality.py; the study's sources with ``quality_n`` drawings per task,
  the first ``n_per_task`` of them the ones checked, plus the real drawings and the closed-form
  baselines of generation/quality.py), merged into ``metric_tables/generation_quality.parquet``,
  and a figure of each source's drawings beside real ones.

Output layout (this module owns it)::

    <out>/                         catalog ``feasibility_study``
    ├── bag/                       the exported drawings (one JointTrajectory each)
    ├── panda_pen.urdf
    ├── study.json                 model, settings, rows, and per exported drawing: task, index, key_id
    ├── drawings.parquet           PER_DRAWING rows of every drawing at every setting (+ task order)
    ├── feasibility_<source>.png   the grid (after repair, at the catalog's compliance)
    ├── generation_quality.parquet this study's rows of the generation-quality table
    ├── samples.png                every source's drawings (rasters) beside real test drawings
    └── animations/<task>_<i>.gif  the Panda drawing the first exported drawings of each task
                                   (``generate.animation``, export/animation.py)
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from trajectory_lib.export.ros2 import TOPIC, write_bag
from trajectory_lib.evaluation.generation_quality import write_quality
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.generate import RobotReady, generate_trajectories, make_robot_ready
from trajectory_lib.generation.outputs import PER_DRAWING, drawing_rows, merge_summary, summary_rows, write_animations
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import PandaModel

FORMAT = "trajectory_lib.feasibility_study/1"
SOURCES = ("test", "prior", "aggregate", "parzen", "diffusion")
LATENT_PRIORS = ("parzen", "diffusion")  # sources drawn from a prior fitted after training (model/latent_prior.py)
AGGREGATE_FIT = 256  # train drawings per task the aggregate source is fitted to (generate.py)
QUALITY_NAMES = {"test": "reconstruction"}  # a study source's name in the generation-quality table


@dataclass(frozen=True)
class StudySettings:
    n_per_task: int = 8
    # "test": posteriors of the task's first n test drawings; "prior": the model's p(z | y); "aggregate": the
    # Gaussian fitted to the task's train posteriors; "parzen", "diffusion": the latent priors (generate.py)
    sources: tuple[str, ...] = ("test", "prior", "parzen")  # the posteriors, the model's p(z | y), the chosen prior
    compliance_mm: tuple[float, ...] = (2.0, 8.0)  # the first is the exported setting
    repair_off_too: bool = True  # also report the rate as decoded
    # drawings per task and source of the generation-quality table (evaluation/generation_quality.py;
    # its first n_per_task are the ones checked on the robot); 0: no table
    quality_n: int = 64

    def __post_init__(self) -> None:
        if self.n_per_task < 1:
            raise ValueError(f"n_per_task = {self.n_per_task}: must be >= 1")
        if not self.sources or set(self.sources) - set(SOURCES):
            raise ValueError(f"sources {list(self.sources)}: must be some of {list(SOURCES)}")
        if not self.compliance_mm or min(self.compliance_mm) <= 0:
            raise ValueError(f"compliance_mm {list(self.compliance_mm)}: must be positive millimetres")
        if self.quality_n < 0:
            raise ValueError(f"quality_n = {self.quality_n}: must be >= 0 (0: no generation-quality table)")


def run_study(model: Any, model_info: dict[str, Any], tasks: list[str], manifest_path: str | os.PathLike[str],
              robot: PandaModel, scene: SceneConfig, world_T_canvas: np.ndarray, dataset_version: str,
              cfg: GenerateConfig, settings: StudySettings, out_dir: str | os.PathLike[str],
              summary_path: str | os.PathLike[str] | None = None,
              progress: Callable[[int, int, str], None] | None = None,
              recogniser_dir: str | os.PathLike[str] | None = None,
              quality_path: str | os.PathLike[str] | None = None,
              latent_priors: dict[str, Any] | None = None) -> dict[str, Any]:
    """The study of the module docstring; returns rows, paths and the per-task table of the export.
    With ``recogniser_dir`` (evaluation/recogniser.py) and ``settings.quality_n`` also the
    generation-quality table (``generation_quality.parquet``, merged into ``quality_path``)."""
    from trajectory_lib.generation.quality import SourceJoints

    for kind in set(settings.sources) & set(LATENT_PRIORS) - set(latent_priors or {}):
        raise ValueError(f"source {kind!r} needs the model's latent prior of that kind (model/latent_prior.py)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = settings.n_per_task
    quality = recogniser_dir is not None and settings.quality_n > 0
    n_all = max(n, settings.quality_n) if quality else n
    model_sources: dict[str, tuple[SourceJoints, dict[int, RobotReady]]] = {}
    summaries: list[dict[str, Any]] = []
    drawings: list[dict[str, Any]] = []
    exported: list[tuple[str, RobotReady]] = []  # (task, ready) at the exported setting
    grids: dict[str, list[tuple[str, RobotReady]]] = {}
    total, done = len(tasks) * len(settings.sources), 0
    for source in settings.sources:
        for task in tasks:
            every = generate_trajectories(model, tasks, task, n_all, cfg.seed, n_all if source == "test" else None,
                                          manifest_path, AGGREGATE_FIT if source == "aggregate" else None,
                                          (latent_priors or {}).get(source))
            gen = replace(every, joints=every.joints[:n], key_ids=every.key_ids[:n],  # the ones checked
                          pen_down=every.pen_down[:n] if every.pen_down is not None else None,
                          source=f"test:{n}" if source == "test" else every.source)
            name = QUALITY_NAMES.get(source, source)
            label = tasks.index(task)
            src = model_sources.setdefault(name, (SourceJoints(name, tasks, {}, {},
                                                               {} if every.pen_down is not None else None), {}))
            src[0].joints[label], src[0].key_ids[label] = every.joints, every.key_ids
            if src[0].pen_down is not None:
                src[0].pen_down[label] = every.pen_down
            keys = {**_model_keys(model_info), "task": task, "source": gen.source, "seed": gen.seed}
            for c, compliance in enumerate(settings.compliance_mm):
                feas = replace(cfg.feasibility, pen_compliance_mm=float(compliance))
                ready = make_robot_ready(gen, robot, scene, feas, cfg.timing, cfg.repair)
                rows = summary_rows(ready, keys, float(compliance), dataset_version)
                summaries += rows if settings.repair_off_too else rows[-1:]
                export = c == 0 and source == settings.sources[0]
                drawings += [{**r, "repair": ready.repaired is not None, "pen_compliance_mm": float(compliance),
                              "bag_index": None, "_exported": export} for r in drawing_rows(ready, keys)]
                if c == 0:
                    grids.setdefault(gen.source, []).append((task, ready))
                    src[1][label] = ready
                if export:
                    exported.append((task, ready))
            done += 1
            if progress:
                progress(done, total, f"{task} ({source})")
    bag_rows, timed = [], []
    for task, ready in exported:
        for i, t in enumerate(ready.timed):
            if t is not None:
                bag_rows.append({"bag_index": len(timed), "task": task, "index": i,
                                 "key_id": ready.generated.key_ids[i], "duration_s": t.duration})
                timed.append(t)
    bag = write_bag(out / "bag", timed)
    shutil.copyfile(robot.urdf_path, out / "panda_pen.urdf")
    animations = write_animations(exported, robot, scene, out / "animations", cfg.animation)
    at = {(r["task"], r["index"]): r["bag_index"] for r in bag_rows}
    for r in drawings:
        if r.pop("_exported"):
            r["bag_index"] = at.get((r["task"], r["index"]))
    per = pd.DataFrame(drawings)
    schema = PER_DRAWING.append(pa.field("repair", pa.bool_())).append(pa.field("pen_compliance_mm", pa.float64()))
    pq.write_table(pa.Table.from_pandas(per[schema.names], schema=schema, preserve_index=False),
                   out / "drawings.parquet")
    figures = {}
    from trajectory_lib.generation.plots import feasibility_grid

    for source, readies in grids.items():
        name = source.split(":")[0]
        figures[name] = str(feasibility_grid(readies, world_T_canvas, f"{model_info['model']} v{model_info.get('model_version')}"
                                             f" from {source}, after repair, pen compliance {settings.compliance_mm[0]:g} mm",
                                             out / f"feasibility_{name}.png"))
    sidecar = {"format": FORMAT, "topic": TOPIC, "bag": "bag", "urdf": "panda_pen.urdf", "model": model_info,
               "dataset_version": dataset_version, "study": {**settings.__dict__},
               "settings": cfg.to_dict(), "rows": summaries, "exported": bag_rows,
               "animations": [os.path.relpath(a, out) for a in animations]}
    quality_rows: list[dict[str, Any]] = []
    if quality:
        say = (lambda what: progress(total, total, what)) if progress else None
        quality_rows, figures["samples"] = _quality(model_sources, manifest_path, recogniser_dir, model_info,
                                                    dataset_version, settings, cfg, robot, scene, out, tasks, say)
        sidecar["quality"] = quality_rows
        write_quality(quality_rows, out / "generation_quality.parquet", merge=False)
        if quality_path is not None:
            write_quality(quality_rows, quality_path)
    (out / "study.json").write_text(json.dumps(sidecar, indent=2, default=str))
    if summary_path is not None:
        merge_summary(summaries, summary_path)
    return {"rows": summaries, "bag": str(bag), "n_exported": len(timed), "sidecar": str(out / "study.json"),
            "drawings": str(out / "drawings.parquet"), "figures": figures, "animations": animations,
            "summary_table": str(summary_path) if summary_path else None, "quality": quality_rows,
            "quality_table": str(out / "generation_quality.parquet") if quality else None}


def _quality(model_sources: dict, manifest_path: str | os.PathLike[str], recogniser_dir: str | os.PathLike[str],
             model_info: dict[str, Any], dataset_version: str, settings: StudySettings, cfg: GenerateConfig,
             robot: PandaModel, scene: SceneConfig, out: Path, tasks: list[str],
             say: Callable[[str], None] | None) -> tuple[list[dict[str, Any]], str]:
    """The generation-quality rows (generation/quality.py) and the figure of samples beside real drawings."""
    from trajectory_lib.generation.plots import samples_beside_real
    from trajectory_lib.generation.quality import quality_table

    keys = {**_model_keys(model_info), "dataset_version": dataset_version}
    rows, drawn = quality_table(model_sources, manifest_path, recogniser_dir, keys, settings.quality_n,
                                settings.n_per_task, cfg.seed, robot, scene, cfg, settings.compliance_mm[0], say)
    shown = ["real-test", *model_sources]
    fig = samples_beside_real(drawn, tasks, shown, rows,
                              f"{model_info['model']} v{model_info.get('model_version')}: drawings as the recogniser "
                              f"sees them (pen down, from FK), real test drawings first", out / "samples.png")
    return rows, str(fig)


def _model_keys(info: dict[str, Any]) -> dict[str, Any]:
    return {"model": info["model"], "model_version": info.get("model_version"), "run_id": info["run_id"],
            "latent": info["latent"], "recipe": info["recipe"]}


def rate_table(rows: list[dict[str, Any]], quality: list[dict[str, Any]] | None = None) -> pd.DataFrame:
    """Rows -> one line per task x source: the rate as decoded and after repair, per compliance,
    the median duration and repair's median tip correction (the printed study table); with the
    generation-quality rows, the source's recognised rate per task too."""
    df = pd.DataFrame(rows)
    df["setting"] = df.apply(lambda r: f"{'repaired' if r.repair else 'decoded'} {r.pen_compliance_mm:g} mm", axis=1)
    wide = df.pivot_table(index=["source", "task"], columns="setting", values="feasibility_rate", sort=False)
    first = df[df.repair & (df.pen_compliance_mm == df.pen_compliance_mm.iloc[0])]
    first = first.set_index(["source", "task"])
    wide["median s"] = first.median_duration_s
    wide["repair mm"] = first.median_tip_correction_mm
    if quality:
        named = {QUALITY_NAMES.get(s.split(":")[0], s.split(":")[0]): s for s in df.source.unique()}
        rate = {(named[q["source"]], q["task"]): q["recognised"] for q in quality if q["source"] in named}
        wide["recognised"] = [rate.get(i, float("nan")) for i in wide.index]
    return wide.reset_index()
