"""Command paths: the dataset trajectories a model is asked to reproduce (SPEC 7).

For each task, the ``per_task`` trajectories of a split that come first in the order of
sha256("eval-command/" + key_id): a pure function of the key_ids, so the same drawings are
commanded whatever the seed, the shard layout or the other data (a key_id keeps its split
across dataset versions, see core/hashing.py). Read straight from the shards (their format is
owned by dataset/shards.py).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajectory_lib.core.config import CanvasConfig
from trajectory_lib.dataset.shards import SPLITS
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.sketches.canvas import is_augmented, world_T_canvas


@dataclass(frozen=True)
class CommandSet:
    split: str
    tasks: list[str]  # label -> category (the dataset's order)
    label: np.ndarray  # (C,) int64, grouped by task, ``per_task`` each (fewer if a split is small)
    index: np.ndarray  # (C,) int64, the command's rank within its task (0 .. per_task - 1)
    key_id: list[str]
    x: np.ndarray  # (C, 512, 7) float32, normalised joints (the model's input)
    pen: np.ndarray  # (C, 512) uint8, 1 = pen down
    canvas_R_world: np.ndarray  # (3, 3): rotates world vectors into the canvas frame
    world_T_canvas: np.ndarray  # (4, 4)
    dataset_version: str
    available: dict[str, int]  # trajectories of the split per task (before choosing)

    def __len__(self) -> int:
        return len(self.label)


def _rank(key_id: str) -> bytes:
    return hashlib.sha256(f"eval-command/{key_id}".encode()).digest()


def choose_commands(manifest_path: str | os.PathLike[str], split: str = "test", per_task: int = 10) -> CommandSet:
    """The command paths of every task from one split of a published dataset."""
    import h5py

    if split not in SPLITS:
        raise ValueError(f"split {split!r}: must be one of {list(SPLITS)}")
    manifest_path = Path(manifest_path)
    manifest = json.loads(manifest_path.read_text())
    tasks = list(manifest["tasks"])
    want = SPLITS.index(split)
    candidates: list[tuple[int, bytes, str, int, int]] = []  # (label, rank, key, shard, row)
    for s, entry in enumerate(manifest["shards"]):
        with h5py.File(manifest_path.parent / entry["file"], "r") as f:
            rows = np.nonzero(f["split"][:] == want)[0]
            labels, keys = f["label"][:], f["key_id"][:]
            candidates += [(int(labels[r]), _rank(k), k, s, int(r)) for r in rows
                           if not is_augmented(k := keys[r].decode())]  # originals only
    available = {t: 0 for t in tasks}
    chosen: list[tuple[int, bytes, str, int, int]] = []
    for label, task in enumerate(tasks):
        mine = sorted(c for c in candidates if c[0] == label)
        available[task] = len(mine)
        if not mine:
            raise ValueError(f"{manifest_path}: task {task!r} has no {split} trajectory to command")
        chosen += mine[:per_task]
    x = np.empty((len(chosen), *_sample_shape(manifest_path, manifest)), np.float32)
    pen = np.empty(x.shape[:2], np.uint8)
    for s, entry in enumerate(manifest["shards"]):
        picks = [(i, c[4]) for i, c in enumerate(chosen) if c[3] == s]
        if not picks:
            continue
        with h5py.File(manifest_path.parent / entry["file"], "r") as f:
            for i, row in picks:
                x[i], pen[i] = f["joints"][row], f["pen"][row]
    T = world_T_canvas(dataset_scene(manifest_path)[0].canvas)
    index = np.concatenate([np.arange(sum(1 for c in chosen if c[0] == k)) for k in range(len(tasks))])
    return CommandSet(split, tasks, np.array([c[0] for c in chosen], np.int64), index.astype(np.int64),
                      [c[2] for c in chosen], x, pen, T[:3, :3].T.copy(), T, manifest["dataset_version"], available)


def dataset_scene(manifest_path: str | os.PathLike[str]) -> tuple[SceneConfig, float]:
    """The scene and pen tip offset the dataset was built in (from its shards' config)."""
    import h5py

    manifest_path = Path(manifest_path)
    first = json.loads(manifest_path.read_text())["shards"][0]["file"]
    with h5py.File(manifest_path.parent / first, "r") as f:
        cfg = json.loads(f.attrs["config"])
    canvas = CanvasConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg["canvas"].items()})
    return SceneConfig.from_dict(canvas, cfg.get("scene", {})), float(cfg.get("pen", {}).get("tip_offset", 0.20))


def _sample_shape(manifest_path: Path, manifest: dict) -> tuple[int, int]:
    import h5py

    with h5py.File(manifest_path.parent / manifest["shards"][0]["file"], "r") as f:
        return tuple(f["joints"].shape[1:])  # type: ignore[return-value]
