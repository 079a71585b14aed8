"""What a generation run writes (this module owns the layout)::

    <out>/                       catalog ``generation_run`` (or --out)
    ├── bag/                     ROS 2 bag (MCAP): one JointTrajectory per feasible drawing (export/ros2.py)
    ├── panda_pen.urdf           the robot the trajectories were checked and timed for
    ├── generation.json          sidecar: model (family, version, run id, latent, recipe), task, source,
    │                            seed, dataset version, settings, and per drawing: valid, reason,
    │                            step, detail, duration, its message index in the bag (or null),
    │                            the verdict as decoded and what repair changed
    ├── feasibility.parquet      the same per drawing, schema PER_DRAWING
    ├── generated.png            the drawings on the canvas: feasible vs rejected (with reasons)
    └── animations/<task>_<i>.gif  the Panda drawing the first ``generate.animation.per_task``
                                 exported drawings (i: the drawing's index), export/animation.py

and the summary table ``metric_tables/feasibility.parquet`` (schema SUMMARY): one row per model x
task x source x seed x repair (off: the drawings as decoded; on: after repair, the bag's) x pen
compliance, feasibility rate, reasons and median duration; a rerun replaces its own rows, other
rows stay. The feasibility study (generation/study.py) writes its rows into the same table.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from trajectory_lib.export.animation import AnimationConfig, animate
from trajectory_lib.export.ros2 import TOPIC, write_bag
from trajectory_lib.generation.generate import RobotReady
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import PandaModel

FORMAT = "trajectory_lib.generation/1"
_KEYS = [pa.field("model", pa.string()), pa.field("model_version", pa.int32()), pa.field("run_id", pa.string()),
         pa.field("latent", pa.int16()), pa.field("recipe", pa.string()), pa.field("task", pa.string()),
         pa.field("source", pa.string()), pa.field("seed", pa.int64())]
PER_DRAWING = pa.schema(_KEYS + [
    pa.field("index", pa.int32()), pa.field("key_id", pa.string()), pa.field("valid", pa.bool_()),
    pa.field("reason", pa.string()), pa.field("step", pa.int32()), pa.field("detail", pa.string()),
    pa.field("pen_down_steps", pa.int32()),
    pa.field("max_depth_mm", pa.float64(), metadata={"unit": "mm"}),
    pa.field("valid_as_decoded", pa.bool_()), pa.field("reason_as_decoded", pa.string()),
    pa.field("reverted", pa.bool_(), metadata={"description": "feasible as decoded, not after repair: exported as decoded"}),
    pa.field("steps_projected", pa.int32(), metadata={"description": "pen-down tips repair put on the surface"}),
    pa.field("steps_lifted", pa.int32(), metadata={"description": "pen-up tips repair lifted to the clearance"}),
    pa.field("max_tip_correction_mm", pa.float64(), metadata={"unit": "mm"}),
    pa.field("median_tip_correction_mm", pa.float64(), metadata={"unit": "mm", "description": "over the steps moved"}),
    pa.field("duration_s", pa.float64(), metadata={"unit": "s", "description": "time-optimal, null if infeasible"}),
    pa.field("bag_index", pa.int32(), metadata={"description": "message index on the bag's topic, null if not exported"})])
SUMMARY = pa.schema(_KEYS + [
    pa.field("repair", pa.bool_(), metadata={"description": "false: as decoded; true: after repair"}),
    pa.field("pen_compliance_mm", pa.float64(), metadata={"unit": "mm"}),
    pa.field("n", pa.int32()), pa.field("feasible", pa.int32()), pa.field("feasibility_rate", pa.float64()),
    pa.field("reasons", pa.string(), metadata={"description": "JSON {reason: count} of the rejected"}),
    pa.field("median_duration_s", pa.float64(), metadata={"unit": "s"}),
    pa.field("median_tip_correction_mm", pa.float64(),
             metadata={"unit": "mm", "description": "after repair: median over drawings of the median tip move "
                                                    "over the steps repair moved"}),
    pa.field("dataset_version", pa.string())])


def write_outputs(ready: RobotReady, model: dict[str, Any], out_dir: str | os.PathLike[str], urdf: str | os.PathLike[str],
                  world_T_canvas: np.ndarray, dataset_version: str, settings: dict[str, Any],
                  summary_path: str | os.PathLike[str] | None = None, animations: list[str] = ()) -> dict[str, Any]:
    """Bag, URDF, sidecar, per-drawing table, figure; merges the summary row. Returns the summary.
    ``animations``: the GIFs written for this run (:func:`write_animations`), named in the sidecar."""
    from trajectory_lib.generation.plots import generated_on_canvas

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    g = ready.generated
    exported = [i for i, t in enumerate(ready.timed) if t is not None]
    bag = write_bag(out / "bag", [ready.timed[i] for i in exported])
    shutil.copyfile(urdf, out / "panda_pen.urdf")
    keys = {"model": model["model"], "model_version": model.get("model_version"), "run_id": model["run_id"],
            "latent": model["latent"], "recipe": model["recipe"], "task": g.task, "source": g.source, "seed": g.seed}
    rows = drawing_rows(ready, keys)
    pq.write_table(pa.Table.from_pandas(pd.DataFrame(rows), schema=PER_DRAWING, preserve_index=False),
                   out / "feasibility.parquet")
    compliance = float(settings["feasibility"]["pen_compliance_mm"])
    summaries = summary_rows(ready, keys, compliance, dataset_version)
    summary = summaries[-1]  # the exported version's
    sidecar = {"format": FORMAT, "topic": TOPIC, "bag": "bag", "urdf": "panda_pen.urdf", "model": model,
               "task": g.task, "source": g.source, "seed": g.seed, "dataset_version": dataset_version,
               "settings": settings, "summary": summary,
               "animations": [os.path.relpath(a, out) for a in animations],
               "drawings": [{k: r[k] for k in ("index", "key_id", "valid", "reason", "step", "detail", "duration_s",
                                               "bag_index", "valid_as_decoded", "reason_as_decoded", "reverted")}
                            | {"repair": ready.repairs[i].to_dict() if ready.repairs and ready.repairs[i] else None}
                            for i, r in enumerate(rows)]}
    (out / "generation.json").write_text(json.dumps(sidecar, indent=2, default=_plain))
    figure = generated_on_canvas(ready, world_T_canvas, f"{model['model']} v{model.get('model_version')}: {g.task} "
                                 f"({g.source}, seed {g.seed})", out / "generated.png")
    if summary_path is not None:
        merge_summary(summaries, summary_path)
    return {"summary": summary, "summaries": summaries, "bag": str(bag), "sidecar": str(out / "generation.json"), "figure": str(figure),
            "table": str(out / "feasibility.parquet"), "summary_table": str(summary_path) if summary_path else None,
            "animations": list(animations)}


def write_animations(drawings: list[tuple[str, RobotReady]], robot: PandaModel, scene: SceneConfig,
                     out_dir: str | os.PathLike[str], cfg: AnimationConfig) -> list[str]:
    """A GIF of the Panda drawing each of the first ``cfg.per_task`` exported drawings of every
    (task, drawings) pair, in one pybullet world of the scene they were checked in; the paths
    (none when ``cfg.enabled`` is off)."""
    from trajectory_lib.simulation.world import PybulletWorld

    if not cfg.enabled or cfg.per_task == 0:
        return []
    jobs = []
    for task, ready in drawings:
        exported = [i for i, t in enumerate(ready.timed) if t is not None][:cfg.per_task]
        for i in exported:
            check, joints = ready.feasibility[i], ready.final.joints[i]
            jobs.append((joints, check.tips, check.pen_down, ready.timed[i].step_times(len(joints)),
                         Path(out_dir) / f"{task.replace(' ', '_')}_{i:02d}.gif"))
    if not jobs:
        return []
    with PybulletWorld(robot, scene) as world:
        return [str(p) for p in animate(world, jobs, cfg)]


def drawing_rows(ready: RobotReady, keys: dict[str, Any]) -> list[dict[str, Any]]:
    """One PER_DRAWING row per drawing: the exported version's verdict, the decoded one's, repair's counts."""
    g, rows, exported = ready.generated, [], 0
    for i, f in enumerate(ready.feasibility):
        t = ready.timed[i]
        d = ready.decoded.feasibility[i]
        rep = ready.repairs[i] if ready.repairs else None
        rows.append({**keys, "index": i, "key_id": g.key_ids[i], "valid": t is not None,  # checked and timed
                     "reason": f.reason or ("timing_failed" if ready.timing_errors[i] else ""), "step": f.step,
                     "detail": f.detail or ready.timing_errors[i], "pen_down_steps": int(f.pen_down.sum()),
                     "max_depth_mm": 1e3 * f.max_depth if np.isfinite(f.max_depth) else None,
                     "duration_s": t.duration if t is not None else None,
                     "bag_index": exported if t is not None else None,
                     "valid_as_decoded": ready.decoded.timed[i] is not None,
                     "reason_as_decoded": d.reason or ("timing_failed" if ready.decoded.timing_errors[i] else ""),
                     "reverted": bool(ready.reverted[i]) if ready.reverted else False,
                     "steps_projected": rep.steps_projected if rep else None,
                     "steps_lifted": rep.steps_lifted if rep else None,
                     "max_tip_correction_mm": rep.max_tip_correction_mm if rep else None,
                     "median_tip_correction_mm": rep.median_tip_correction_mm if rep else None})
        exported += t is not None
    return rows


def summary_rows(ready: RobotReady, keys: dict[str, Any], pen_compliance_mm: float, dataset_version: str
                 ) -> list[dict[str, Any]]:
    """SUMMARY rows: as decoded (repair false), then after repair (true) when repair ran."""
    out = []
    for repaired, v in ((False, ready.decoded), (True, ready.repaired)):
        if v is None:
            continue
        reasons = Counter((f.reason or "timing_failed") for f, t in zip(v.feasibility, v.timed) if t is None)
        durations = [t.duration for t in v.timed if t is not None]
        n = len(v.timed)
        moves = [r.median_tip_correction_mm for r in ready.repairs or [] if r is not None] if repaired else []
        out.append({**keys, "repair": repaired, "pen_compliance_mm": pen_compliance_mm, "n": n,
                    "feasible": v.n_feasible, "feasibility_rate": v.n_feasible / max(n, 1),
                    "reasons": json.dumps(dict(reasons)),
                    "median_duration_s": float(np.median(durations)) if durations else None,
                    "median_tip_correction_mm": float(np.median(moves)) if moves else None,
                    "dataset_version": dataset_version})
    return out


SUMMARY_KEY = ["run_id", "task", "source", "seed", "repair", "pen_compliance_mm"]


def merge_summary(rows: list[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Replace these rows (same SUMMARY_KEY) of the summary table, keep the others; atomic."""
    from trajectory_lib.core.tables import merge_rows

    # a table of the format before repair has no key columns: the new rows replace it
    return merge_rows(pd.DataFrame(rows), path, SUMMARY_KEY, SUMMARY, {"format": FORMAT, "table": "feasibility"})


def _plain(v: Any) -> Any:
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    return str(v)
