"""``--dump-samples``: every commanded and generated trajectory of an evaluation, in HDF5.

Layout (this module owns it; h5py alone reads it; float64 unless said)::

    samples.h5
    ├── attrs: format "trajectory_lib.eval_samples/1", dataset_version, settings (JSON)
    └── <model family>/                 e.g. cvae-latent64; attrs: model_version, run_id, latent, loss
        └── <split>/<condition>/        e.g. test/clean, test/gaussian, train/clean
            ├── label            (C,)          int64, index into the dataset's tasks
            ├── key_id           (C,)          str, the command drawing
            ├── pen              (C, L)        uint8, the command's pen state
            ├── command_joints   (C, L, 7)     rad, float32 (as all *_joints)
            ├── command_tip      (C, L, 3)     m, world frame
            ├── command_tilt     (C, L, 2)     rad, (beta, gamma) (metrics/iso9283.py)
            ├── pose_joints      (C, P, L, 7)  P = pose_samples posterior samples
            ├── pose_tip         (C, P, L, 3)
            ├── pose_tilt        (C, P, L, 2)
            ├── path_joints      (C, N, L, 7)  N = path_samples attained paths
            ├── path_tip         (C, N, L, 3)
            └── path_tilt        (C, N, L, 2)

Every table value can be recomputed from it: e.g. ``paths.path_accuracy_cm`` of command c is
``100 * max_i || mean_n path_tip[c, n, i] - command_tip[c, i] ||``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from trajectory_lib.evaluation.sampling import Poses
from trajectory_lib.evaluation.study import SampleSet

FORMAT = "trajectory_lib.eval_samples/1"
_COMPRESS: dict[str, Any] = {"compression": "lzf", "shuffle": True}


def write_samples(path: str | os.PathLike[str], family: str, model_attrs: dict[str, Any],
                  samples: dict[tuple[str, str], SampleSet], dataset_version: str, settings: dict[str, Any]) -> Path:
    """Add (or replace) one model's group in the file at ``path``."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "a") as f:
        f.attrs.update({"format": FORMAT, "dataset_version": dataset_version, "settings": json.dumps(settings)})
        if family in f:
            del f[family]
        g = f.create_group(family)
        g.attrs.update({k: v for k, v in model_attrs.items() if v is not None})
        for (split, condition), s in samples.items():
            h = g.create_group(f"{split}/{condition}")
            h["label"] = s.label
            h["key_id"] = np.array(s.key_id, dtype=h5py.string_dtype())
            h["pen"] = s.pen
            for name, poses in (("command", s.command), ("pose", s.pose), ("path", s.path)):
                for part in ("joints", "tip", "tilt"):
                    h.create_dataset(f"{name}_{part}", data=getattr(poses, part), **_COMPRESS)
    return path


def copy_models(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> None:
    """Copy every model group of ``src`` into ``dst`` (the flow merges per-model files)."""
    import h5py

    with h5py.File(src, "r") as s, h5py.File(dst, "a") as d:
        d.attrs.update(dict(s.attrs))
        for name in s:
            if name in d:
                del d[name]
            s.copy(s[name], d, name)


def read_samples(path: str | os.PathLike[str], family: str, split: str, condition: str = "clean") -> SampleSet:
    import h5py

    with h5py.File(path, "r") as f:
        h = f[f"{family}/{split}/{condition}"]
        poses = {n: Poses(h[f"{n}_joints"][:], h[f"{n}_tip"][:], h[f"{n}_tilt"][:]) for n in ("command", "pose", "path")}
        return SampleSet(poses["command"], poses["pose"], poses["path"], h["label"][:],
                         [k.decode() for k in h["key_id"][:]], h["pen"][:])
