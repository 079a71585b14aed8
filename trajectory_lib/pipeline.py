"""The functions the build's planning tasks compute with: waypoints -> a batch of validated
trajectories (:func:`plan_piece`, :func:`save_pieces`, :func:`plan_and_validate`); a category
file's records and waypoints come from :func:`trajectory_lib.sketches.ingest.ingest_to_waypoints`. They run in the local
pool's processes or inline (a Dask worker). Per-process scratch (robot model, planner, pybullet
client) is made once per configuration and reused by later batches in the same process.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import asdict, dataclass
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
# A worker's planner and pybullet client serve one piece at a time: tasks that compute in the
# flow's own threads (run.execution.workers = 0) take turns.
_WORKER_LOCK = threading.Lock()


class _Worker:
    def __init__(self, cfg: RunConfig):
        self.robot = PandaModel(tip_offset=cfg.pen.tip_offset)
        canvas = CanvasConfig(**{**asdict(cfg.canvas), "center_xyz": tuple(cfg.canvas.center_xyz)})
        self.scene = SceneConfig.from_dict(canvas, asdict(cfg.scene))
        planning = asdict(cfg.planning)
        traj = TrajectoryConfig(transit_metres_per_rad=planning.pop("transit_metres_per_rad"),
                                vertical_floor=planning.pop("vertical_floor"),
                                planning=PlanningConfig(**planning), max_joint_step=cfg.validation.max_joint_step)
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


@dataclass
class PlannedPiece:
    """What a worker returns for drawings [start, stop) of a waypoint file: the valid ones'
    arrays, in index order, and every rejection (index, reason, detail, stage)."""

    indices: list[int]
    keep: list[int]
    joints: np.ndarray  # (V, n_max, 7)
    pen: np.ndarray  # (V, n_max) uint8
    stroke: np.ndarray  # (V, n_max) int16
    tip_xyz: np.ndarray  # (V, n_max, 3), the validator's (see shards.py)
    max_tip_error: np.ndarray  # (V,)
    vertices_dropped: np.ndarray  # (V,) int32
    transit_methods: list[list[int]]
    rejected: list[tuple[int, str, str, str]]
    planned: int
    queries: int
    timing: dict[str, float]
    worker_pid: int


def plan_piece(waypoints_path: str | Path, start: int, stop: int, cfg: RunConfig) -> PlannedPiece:
    """Make and validate trajectories for drawings [start, stop) of a waypoint file (the unit of
    work a pool process runs; a batch is one piece or several)."""
    with _WORKER_LOCK:
        return _plan_piece(waypoints_path, start, stop, cfg)


def _plan_piece(waypoints_path: str | Path, start: int, stop: int, cfg: RunConfig) -> PlannedPiece:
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
    piece = PlannedPiece(
        indices=indices, keep=keep, joints=np.array([planned[i].joints for i in keep]).reshape(-1, n_max, 7),
        pen=np.array([planned[i].pen for i in keep], np.uint8).reshape(len(keep), n_max),
        stroke=np.array([planned[i].stroke for i in keep], np.int16).reshape(len(keep), n_max),
        tip_xyz=np.array(tips, float).reshape(-1, n_max, 3), max_tip_error=np.array(errors, float),
        vertices_dropped=np.array([planned[i].vertices_dropped for i in keep], np.int32),
        transit_methods=[list(planned[i].transit_methods) for i in keep], rejected=sorted(rejected),
        planned=len(planned), queries=queries, timing={}, worker_pid=os.getpid())
    piece.timing = {"setup_load": t1 - t0, "ik_plan_resample": t2 - t1, "validate": t3 - t2,
                    "fk_write": time.perf_counter() - t3}
    return piece


def save_pieces(pieces: list[PlannedPiece], waypoints_path: str | Path, cfg: RunConfig, out_path: str | Path,
                source_sha256: str | None = None) -> dict[str, Any]:
    """Write the pieces of one batch (in drawing order) as its trajectory artifact; the batch's
    stats, with the pieces' timings summed.

    ``source_sha256``: the waypoint file's digest when the caller has it (the ingest task's
    result); a category file at paper scale is ~700 MB, and hashing it for each of its ~400
    batches would cost more than planning them."""
    t0 = time.perf_counter()
    ws = load_waypoint_set(waypoints_path)
    keep = [i for p in pieces for i in p.keep]
    rejected = sorted(r for p in pieces for r in p.rejected)
    methods = [m for p in pieces for m in p.transit_methods]

    def cat(name: str) -> np.ndarray:
        return np.concatenate([getattr(p, name) for p in pieces])

    batch = TrajectoryBatch(
        joints=cat("joints"), pen=cat("pen"), stroke=cat("stroke"), tip_xyz=cat("tip_xyz"),
        label=ws.label[keep].astype(np.int16), key_id=ws.key_id[keep], word=ws.word[keep],
        countrycode=ws.countrycode[keep], max_tip_error=cat("max_tip_error"),
        vertices_dropped=cat("vertices_dropped"),
        transit_method=np.array([m for ms in methods for m in ms], np.uint8),
        transit_offsets=np.concatenate([[0], np.cumsum([len(m) for m in methods])]).astype(np.int64),
        rejected_key_id=np.array([ws.key_id[r[0]] for r in rejected], dtype=str),
        rejected_reason=np.array([r[1] for r in rejected], dtype=str),
        rejected_detail=np.array([r[2] for r in rejected], dtype=str),
        rejected_stage=np.array([r[3] for r in rejected], dtype=str),
        source_sha256=source_sha256 or sha256_file(waypoints_path),
        config_json=json.dumps(cfg.trajectory_dict(), sort_keys=True, default=str))
    save_batch(batch, out_path)
    # timings go to the task result, never into the artifact: equal inputs give equal bytes
    timing = {k: sum(p.timing[k] for p in pieces) for k in pieces[0].timing}
    timing["fk_write"] += time.perf_counter() - t0
    reasons: dict[str, int] = {}
    for r in rejected:
        reasons[r[1]] = reasons.get(r[1], 0) + 1
    errors = batch.max_tip_error
    return {"path": str(out_path), "drawings": sum(len(p.indices) for p in pieces),
            "planned": sum(p.planned for p in pieces), "valid": len(keep),
            "rejected": len(rejected), "rejection_reasons": reasons,
            "transits_ompl": int(batch.transit_method.sum()), "transits": int(len(batch.transit_method)),
            "max_tip_error": float(errors.max(initial=0.0)),
            "vertices_dropped": int(batch.vertices_dropped.sum()),
            "drawings_with_dropped_vertices": int((batch.vertices_dropped > 0).sum()),
            "collision_queries": sum(p.queries for p in pieces), "timing": timing, "pieces": len(pieces),
            "worker_pids": sorted({p.worker_pid for p in pieces})}


def piece_bounds(start: int, stop: int, piece_size: int) -> list[tuple[int, int]]:
    """[start, stop) cut into consecutive pieces of at most ``piece_size`` drawings."""
    return [(a, min(a + piece_size, stop)) for a in range(start, stop, piece_size)] or [(start, stop)]


def plan_and_validate(waypoints_path: str | Path, start: int, stop: int, cfg: RunConfig,
                      out_path: str | Path, source_sha256: str | None = None) -> dict[str, Any]:
    """Make, validate and write trajectories for drawings [start, stop) of a waypoint file, in
    this process (one piece)."""
    return save_pieces([plan_piece(waypoints_path, start, stop, cfg)], waypoints_path, cfg, out_path, source_sha256)
