"""Plan and validate one batch of drawings: waypoints in, trajectory artifact out.

The function tasks call. Per-process scratch (robot model, planner, pybullet client) is made
once per configuration and reused by later batches in the same worker process.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from trajectory_lib.sketches.canvas import load_waypoint_set
from trajectory_lib.core.config import CanvasConfig, RunConfig
from trajectory_lib.planning.transits import PlanningConfig
from trajectory_lib.core.fileio import sha256_file
from trajectory_lib.robot.panda import PandaModel
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.simulation.validator import ValidationConfig, Validator
from trajectory_lib.simulation.world import PybulletWorld
from trajectory_lib.planning.builder import TrajectoryBuilder, TrajectoryConfig
from trajectory_lib.dataset.trajectory_io import TrajectoryBatch, save_batch

_WORKERS: dict[str, "_Worker"] = {}


class _Worker:
    def __init__(self, cfg: RunConfig):
        self.robot = PandaModel(tip_offset=cfg.pen.tip_offset)
        canvas = CanvasConfig(**{**asdict(cfg.canvas), "center_xyz": tuple(cfg.canvas.center_xyz)})
        self.scene = SceneConfig.from_dict(canvas, asdict(cfg.scene))
        traj = TrajectoryConfig(planning=PlanningConfig(**asdict(cfg.planning)),
                                max_joint_step=cfg.validation.max_joint_step)
        self.builder = TrajectoryBuilder(self.robot, self.scene, cfg.pen, traj)
        validation = ValidationConfig(max_tip_error=cfg.validation.max_tip_error,
                                      max_joint_step=cfg.validation.max_joint_step,
                                      pen_up_clearance=cfg.scene.pen_up_clearance,
                                      collision_check=cfg.validation.collision_check)  # type: ignore[arg-type]
        # lives as long as the worker process (pybullet disconnects at exit)
        self.world = PybulletWorld(self.robot, self.scene, validation.penetration_tolerance).__enter__()
        self.sim = Validator(self.world, validation)


def worker_for(cfg: RunConfig) -> _Worker:
    key = json.dumps(cfg.to_dict(), sort_keys=True, default=str)
    if key not in _WORKERS:
        _WORKERS[key] = _Worker(cfg)
    return _WORKERS[key]


def plan_and_validate(waypoints_path: str | Path, start: int, stop: int, cfg: RunConfig,
                      out_path: str | Path) -> dict[str, Any]:
    """Make and validate trajectories for drawings [start, stop) of a waypoint file."""
    t0 = time.perf_counter()
    w = worker_for(cfg)
    ws = load_waypoint_set(waypoints_path)
    indices = list(range(start, min(stop, len(ws))))
    t1 = time.perf_counter()
    planned, rejections = w.builder.build(ws, indices)
    t2 = time.perf_counter()
    keep, errors, tips = [], [], []
    queries = 0
    rejected = [(int(r.index), r.reason, r.detail, "planning") for r in rejections]
    for i in indices:
        if i not in planned:
            continue
        p = planned[i]
        res = w.sim.validate(p.joints, p.pen, p.stroke, p.polylines)
        queries += res.queries
        if res.valid:
            keep.append(i)
            errors.append(res.max_tip_error)
            tips.append(res.tip_xyz)
        else:
            rejected.append((i, res.reason, res.detail, "validation"))
    t3 = time.perf_counter()
    n_max = w.builder.config.n_max
    joints = np.array([planned[i].joints for i in keep]).reshape(-1, n_max, 7)
    tip = np.array(tips, float).reshape(-1, n_max, 3)  # the validator's (see shards.py)
    methods = [planned[i].transit_methods for i in keep]
    rejected.sort()
    batch = TrajectoryBatch(
        joints=joints, pen=np.array([planned[i].pen for i in keep], np.uint8).reshape(len(keep), n_max),
        stroke=np.array([planned[i].stroke for i in keep], np.int16).reshape(len(keep), n_max),
        tip_xyz=tip, label=ws.label[keep].astype(np.int16), key_id=ws.key_id[keep], word=ws.word[keep],
        countrycode=ws.countrycode[keep], max_tip_error=np.array(errors, float),
        vertices_dropped=np.array([planned[i].vertices_dropped for i in keep], np.int32),
        transit_method=np.array([m for ms in methods for m in ms], np.uint8),
        transit_offsets=np.concatenate([[0], np.cumsum([len(m) for m in methods])]).astype(np.int64),
        rejected_key_id=np.array([ws.key_id[r[0]] for r in rejected], dtype=str),
        rejected_reason=np.array([r[1] for r in rejected], dtype=str),
        rejected_detail=np.array([r[2] for r in rejected], dtype=str),
        rejected_stage=np.array([r[3] for r in rejected], dtype=str),
        source_sha256=sha256_file(waypoints_path), config_json=json.dumps(cfg.to_dict(), sort_keys=True, default=str))
    save_batch(batch, out_path)
    t4 = time.perf_counter()
    # timings go to the task result, never into the artifact: equal inputs give equal bytes
    timing = {"setup_load": t1 - t0, "ik_plan_resample": t2 - t1, "validate": t3 - t2, "fk_write": t4 - t3}
    reasons: dict[str, int] = {}
    for r in rejected:
        reasons[r[1]] = reasons.get(r[1], 0) + 1
    return {"path": str(out_path), "drawings": len(indices), "planned": len(planned), "valid": len(keep),
            "rejected": len(rejected), "rejection_reasons": reasons,
            "transits_ompl": int(batch.transit_method.sum()), "transits": int(len(batch.transit_method)),
            "max_tip_error": float(max(errors, default=0.0)),
            "vertices_dropped": int(batch.vertices_dropped.sum()),
            "drawings_with_dropped_vertices": int((batch.vertices_dropped > 0).sum()),
            "collision_queries": queries, "timing": timing, "worker_pid": os.getpid()}

