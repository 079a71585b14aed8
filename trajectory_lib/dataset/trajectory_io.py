"""The trajectory artifact: one ``.npz`` per planning batch (``trajectories`` in the catalog).

Schema (N valid trajectories, R rejected drawings, T transits in all)::

    joints          (N, 512, 7) float64  joint angles, rad (normalised only in the HDF5 shards)
    pen             (N, 512)    uint8    1 = pen down
    stroke          (N, 512)    int16    stroke index on pen-down steps, -1 on pen-up steps
    tip_xyz         (N, 512, 3) float64  pen-tip position from the validation (see shards.py), world frame, m
    label           (N,)        int16    task index (run.ingest.categories)
    key_id, word, countrycode  (N,) str
    max_tip_error   (N,)        float64  pybullet: max pen-down tip distance to the stroke, m
    vertices_dropped (N,)       int32    stroke vertices that are not samples (a stroke with more
                                         vertices than its samples keeps the most important ones)
    transit_method  (T,)        uint8    0 straight joint segment, 1 OMPL (planning.TransitMethod)
    transit_offsets (N+1,)      int64    transits of trajectory i: transit_offsets[i]:[i+1]
    rejected_key_id, rejected_reason, rejected_detail, rejected_stage  (R,) str
    source_sha256   ()          str      of the waypoints file the batch came from
    config_json     ()          str      the configuration sections that made it (core.config
                                         TRAJECTORY_SECTIONS: canvas, pen, scene, planning, validation)
Written under a temporary name and renamed when complete, byte-for-byte reproducible (fixed zip
timestamps, no timings): equal inputs give an equal file and an equal sha256.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajectory_lib.core.fileio import save_npz_atomic


@dataclass
class TrajectoryBatch:
    joints: np.ndarray
    pen: np.ndarray
    stroke: np.ndarray
    tip_xyz: np.ndarray
    label: np.ndarray
    key_id: np.ndarray
    word: np.ndarray
    countrycode: np.ndarray
    max_tip_error: np.ndarray
    vertices_dropped: np.ndarray
    transit_method: np.ndarray
    transit_offsets: np.ndarray
    rejected_key_id: np.ndarray
    rejected_reason: np.ndarray
    rejected_detail: np.ndarray
    rejected_stage: np.ndarray
    source_sha256: str
    config_json: str

    def __len__(self) -> int:
        return len(self.key_id)


_SCALARS = ("source_sha256", "config_json")


def save_batch(batch: TrajectoryBatch, path: str | os.PathLike[str]) -> Path:
    return save_npz_atomic(path, {k: getattr(batch, k) for k in batch.__dataclass_fields__})


def load_batch(path: str | os.PathLike[str]) -> TrajectoryBatch:
    with np.load(path, allow_pickle=False) as z:
        return TrajectoryBatch(**{k: (str(z[k]) if k in _SCALARS else z[k]) for k in TrajectoryBatch.__dataclass_fields__})
