"""The recogniser: a small CNN that names the task of a drawing from its pen-down raster. It
scores generated drawings (evaluation/generation_quality.py); it never trains a generator nor
filters the drawings it scores.

Trained on the *train* split of one dataset version only (every row, augmented copies
included), its accuracy reported on the val split's original drawings. Rasters come from the
joints by FK (evaluation/raster.py), the same rendering for dataset and generated trajectories.
Deterministic: the same dataset version and settings give the same weights (seeded
initialisation, shuffling and shifts; one thread while it trains).

Net: three 3x3 conv + ReLU + 2x2 max-pool blocks (16, 32, 64 channels; 32 -> 4 pixels), a
``features``-wide ReLU layer (the features of the Fréchet distance) and the task logits. Trained
with Adam on cross entropy, each batch shifted by up to ``shift_px`` pixels (the drawings sit
anywhere on the canvas).

On-disk (catalog ``recogniser``, one folder per dataset version and settings key)::

    recogniser.safetensors   the net's state_dict
    recogniser.json          format, dataset_version, tasks, config, settings_key,
                             train_n, val_n, val_accuracy, val_accuracy_per_task, seconds,
                             mlflow_run_id (the run it is logged in, or null)
    rasters.npz              what it was trained and validated on: train_x, val_x (N, S, S)
                             uint8 (raster x 255), train_y, val_y (N,) int64; the train
                             rasters are the memorisation reference (generation_quality.py)

written to a temporary sibling and renamed, so a folder is whole or absent.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from trajectory_lib.core.hashing import settings_key as _settings_key
from trajectory_lib.evaluation.raster import RASTER_SIZE

FORMAT = "trajectory_lib.recogniser/1"
WEIGHTS, SIDECAR, RASTERS = "recogniser.safetensors", "recogniser.json", "rasters.npz"
EXPERIMENT = "recogniser"


@dataclass(frozen=True)
class RecogniserConfig:
    size: int = RASTER_SIZE
    features: int = 64
    epochs: int = 8
    batch_size: int = 128
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    shift_px: int = 2
    seed: int = 0

    def key(self) -> str:
        return _settings_key(asdict(self))


class RecogniserNet(nn.Module):
    def __init__(self, n_tasks: int, cfg: RecogniserConfig):
        super().__init__()
        blocks: list[nn.Module] = []
        c_in = 1
        for c in (16, 32, 64):
            blocks += [nn.Conv2d(c_in, c, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
            c_in = c
        self.conv = nn.Sequential(*blocks)
        self.embed = nn.Sequential(nn.Flatten(), nn.Linear(64 * (cfg.size // 8) ** 2, cfg.features), nn.ReLU())
        self.head = nn.Linear(cfg.features, n_tasks)

    def features(self, x: Tensor) -> Tensor:
        return self.embed(self.conv(x[:, None]))

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.features(x))


@dataclass
class Recogniser:
    net: RecogniserNet
    tasks: list[str]
    info: dict[str, Any]  # the sidecar

    @torch.no_grad()
    def scores(self, rasters: np.ndarray, batch: int = 512) -> tuple[np.ndarray, np.ndarray]:
        """(logits (N, tasks), features (N, features)) of rasters (N, size, size)."""
        self.net.eval()
        logits, feats = [], []
        for s in range(0, len(rasters), batch):
            f = self.net.features(torch.as_tensor(rasters[s:s + batch], dtype=torch.float32))
            feats.append(f.numpy())
            logits.append(self.net.head(f).numpy())
        k = len(self.tasks)
        return (np.concatenate(logits) if logits else np.zeros((0, k), np.float32),
                np.concatenate(feats) if feats else np.zeros((0, self.net.head.in_features), np.float32))

    def predict(self, rasters: np.ndarray) -> np.ndarray:
        return self.scores(rasters)[0].argmax(1)


def _shifted(x: Tensor, gen: torch.Generator, shift: int) -> Tensor:
    """Each image rolled by its own (dr, dc) in [-shift, shift], zero-filled (no wrap-around)."""
    if shift <= 0:
        return x
    n, h, w = x.shape
    pad = torch.nn.functional.pad(x, (shift, shift, shift, shift))
    d = torch.randint(0, 2 * shift + 1, (n, 2), generator=gen)
    rows = d[:, 0, None] + torch.arange(h)[None]
    cols = d[:, 1, None] + torch.arange(w)[None]
    return pad[torch.arange(n)[:, None, None], rows[:, :, None], cols[:, None, :]]


def train_recogniser(train_x: np.ndarray, train_y: np.ndarray, val_x: np.ndarray, val_y: np.ndarray,
                     tasks: list[str], cfg: RecogniserConfig = RecogniserConfig(),
                     progress: Callable[[int, int, float], None] | None = None) -> Recogniser:
    """Fit on (train_x, train_y), report on (val_x, val_y): rasters (N, size, size), labels (N,)."""
    if len(train_x) == 0:
        raise ValueError("the recogniser needs train drawings: the train split is empty")
    start = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # deterministic and cheap: the net is tiny
    try:
        torch.manual_seed(cfg.seed)
        net = RecogniserNet(len(tasks), cfg)
        gen = torch.Generator().manual_seed(cfg.seed + 1)
        opt = torch.optim.Adam(net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
        x, y = torch.as_tensor(train_x, dtype=torch.float32), torch.as_tensor(train_y, dtype=torch.int64)
        steps = cfg.epochs * -(-len(x) // cfg.batch_size)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.learning_rate, total_steps=steps)
        for epoch in range(cfg.epochs):
            net.train()
            order = torch.randperm(len(x), generator=gen)
            total = 0.0
            for s in range(0, len(x), cfg.batch_size):
                idx = order[s:s + cfg.batch_size]
                loss = nn.functional.cross_entropy(net(_shifted(x[idx], gen, cfg.shift_px)), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
            if progress:
                progress(epoch + 1, cfg.epochs, total / len(x))
    finally:
        torch.set_num_threads(threads)
    rec = Recogniser(net.eval(), list(tasks), {})
    pred = rec.predict(val_x) if len(val_x) else np.zeros(0, np.int64)
    per_task = {t: float(np.mean(pred[val_y == k] == k)) for k, t in enumerate(tasks) if (val_y == k).any()}
    rec.info = {"format": FORMAT, "tasks": list(tasks), "config": asdict(cfg), "settings_key": cfg.key(),
                "train_n": int(len(train_x)), "val_n": int(len(val_x)),
                "val_accuracy": float(np.mean(pred == val_y)) if len(val_x) else float("nan"),
                "val_accuracy_per_task": per_task, "seconds": round(time.perf_counter() - start, 2)}
    return rec


def save(rec: Recogniser, out_dir: str | os.PathLike[str], rasters: dict[str, np.ndarray] | None = None) -> Path:
    """The folder of the module docstring, whole or absent (temporary sibling, then a rename)."""
    from safetensors.torch import save_file

    out = Path(out_dir)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in rec.net.state_dict().items()}, tmp / WEIGHTS)
    (tmp / SIDECAR).write_text(json.dumps(rec.info, indent=2))
    if rasters is not None:
        np.savez(tmp / RASTERS, **{k: _to_u8(v) if k.endswith("_x") else v for k, v in rasters.items()})
    if out.exists():  # another process made the same one meanwhile: the same weights (deterministic)
        shutil.rmtree(tmp)
        return out
    os.replace(tmp, out)
    return out


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.round(np.clip(x, 0, 1) * 255).astype(np.uint8)


def load_rasters(folder: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The folder's rasters.npz, rasters back to float32 in [0, 1]."""
    with np.load(Path(folder) / RASTERS) as z:
        return {k: z[k].astype(np.float32) / 255 if k.endswith("_x") else z[k] for k in z.files}


def split_drawings(manifest_path: str | os.PathLike[str], split: str, originals_only: bool = False
                   ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(joints (N, 512, 7) float32 normalised, label (N,), key_id) of one split, in shard order
    (the shards' format: dataset/shards.py)."""
    import h5py

    from trajectory_lib.dataset.shards import SPLITS
    from trajectory_lib.sketches.canvas import is_augmented

    manifest_path = Path(manifest_path)
    manifest = json.loads(manifest_path.read_text())
    want = SPLITS.index(split)
    xs, ys, keys = [], [], []
    for entry in manifest["shards"]:
        with h5py.File(manifest_path.parent / entry["file"], "r") as f:
            k = [b.decode() for b in f["key_id"][:]]
            rows = np.nonzero(f["split"][:] == want)[0]
            if originals_only:
                rows = np.array([r for r in rows if not is_augmented(k[r])], np.int64)
            if len(rows):
                xs.append(f["joints"][:][rows])
                ys.append(f["label"][:][rows].astype(np.int64))
                keys += [k[r] for r in rows]
    if not xs:
        return np.zeros((0, 512, 7), np.float32), np.zeros(0, np.int64), []
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys), keys


def fit_or_load(manifest_path: str | os.PathLike[str], folder: str | os.PathLike[str],
                cfg: RecogniserConfig = RecogniserConfig(), uri: str | None = None,
                progress: Callable[[str], None] | None = None) -> tuple[Recogniser, Path]:
    """The recogniser of this dataset version and settings: loaded from ``folder`` when it is
    there, else rendered, trained, logged in MLflow (``uri``) and saved there."""
    from trajectory_lib.evaluation.commands import dataset_scene
    from trajectory_lib.evaluation.raster import render
    from trajectory_lib.robot.panda import PandaModel

    folder = Path(folder)
    if (folder / SIDECAR).exists():
        return load(folder), folder
    manifest = json.loads(Path(manifest_path).read_text())
    scene, tip_offset = dataset_scene(manifest_path)
    robot = PandaModel(tip_offset=tip_offset)
    data: dict[str, np.ndarray] = {}
    for split, originals in (("train", False), ("val", True)):
        joints, label, _ = split_drawings(manifest_path, split, originals)
        if progress:
            progress(f"recogniser: rendering {len(joints)} {split} drawings")
        data[f"{split}_x"], data[f"{split}_y"] = render(joints, robot, scene.canvas, cfg.size), label
    say = (lambda e, n, loss: progress(f"recogniser: epoch {e}/{n}, loss {loss:.3f}")) if progress else None
    rec = train_recogniser(data["train_x"], data["train_y"], data["val_x"], data["val_y"], list(manifest["tasks"]),
                           cfg, say)
    rec.info = {**rec.info, "dataset_version": manifest["dataset_version"], "mlflow_run_id": None}
    if uri is not None:
        tmp = folder.with_name(f".{folder.name}.log-{os.getpid()}")
        save(rec, tmp)
        rec.info["mlflow_run_id"] = log_recogniser(rec, tmp, uri)
        shutil.rmtree(tmp, ignore_errors=True)
    return rec, save(rec, folder, data)


def load(folder: str | os.PathLike[str]) -> Recogniser:
    from safetensors.torch import load_file

    folder = Path(folder)
    info = json.loads((folder / SIDECAR).read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{folder}: not a recogniser of format {FORMAT} ({info.get('format')!r})")
    net = RecogniserNet(len(info["tasks"]), RecogniserConfig(**info["config"]))
    net.load_state_dict(load_file(folder / WEIGHTS))
    return Recogniser(net.eval(), list(info["tasks"]), info)


def log_recogniser(rec: Recogniser, folder: str | os.PathLike[str], uri: str,
                   artifact_root: str | os.PathLike[str] | None = None) -> str:
    """One MLflow run in the ``recogniser`` experiment: the dataset version (tag), the settings
    (params), the val accuracy (metrics), the folder (artifacts). Returns the run id."""
    from trajectory_lib.model.registry import default_artifacts, experiment_id, mlflow_client

    client = mlflow_client(uri)
    exp = experiment_id(client, EXPERIMENT, Path(artifact_root) if artifact_root else default_artifacts(uri))
    run = client.create_run(exp, run_name=f"recogniser-{rec.info['dataset_version']}",
                            tags={"dataset_version": rec.info["dataset_version"], "role": "scorer"})
    rid = run.info.run_id
    for k, v in rec.info["config"].items():
        client.log_param(rid, k, v)
    client.log_metric(rid, "val_accuracy", rec.info["val_accuracy"])
    for t, a in rec.info["val_accuracy_per_task"].items():
        client.log_metric(rid, f"val_accuracy_{t.replace(' ', '_')}", a)
    client.log_metric(rid, "train_n", rec.info["train_n"])
    client.log_artifacts(rid, str(folder), "recogniser")
    client.set_terminated(rid)
    return rid
