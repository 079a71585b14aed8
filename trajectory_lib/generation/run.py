"""A generation run end to end (library side of ``flow run generate``) and the dataset export
(``flow export ros``): load through the registry, generate, check, time, write."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from trajectory_lib.dataset.versions import pinned
from trajectory_lib.evaluation.commands import dataset_scene
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.generate import generate_trajectories, make_robot_ready
from trajectory_lib.generation.outputs import write_animations, write_outputs
from trajectory_lib.generation.study import StudySettings
from trajectory_lib.robot.panda import PandaModel
from trajectory_lib.sketches.canvas import world_T_canvas


def generate_for_robot(model_uri: str, uri: str, manifest_path: str | os.PathLike[str], task: str,
                       cfg: GenerateConfig, out_dir: str | os.PathLike[str], from_test: int | None = None,
                       summary_path: str | os.PathLike[str] | None = None,
                       latent_prior_dir: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """``cfg.n`` drawings of ``task`` (from the first ``from_test`` test drawings' posteriors, or
    from the latent prior in ``latent_prior_dir``, or from the model's own p(z | y)), repaired,
    checked, timed and written (bag, sidecar, table, figure, animations)."""
    from trajectory_lib.evaluation.run import model_info
    from trajectory_lib.model.registry import load_model

    with pinned(manifest_path) as manifest_path:  # the version stays whole while it is read
        manifest = json.loads(Path(manifest_path).read_text())
        model, meta = load_model(model_uri, uri, manifest_path=manifest_path)
        info = model_info(model_uri, uri, meta, manifest)
        scene, tip_offset = dataset_scene(manifest_path)
        robot = PandaModel(tip_offset=tip_offset)
        prior = _latent_prior(latent_prior_dir, meta) if latent_prior_dir and not from_test else None
        gen = generate_trajectories(model, meta["tasks"], task, cfg.n, cfg.seed, from_test, manifest_path,
                                    latent_prior=prior)
        ready = make_robot_ready(gen, robot, scene, cfg.feasibility, cfg.timing, cfg.repair)
        animations = write_animations([(task, ready)], robot, scene, Path(out_dir) / "animations", cfg.animation)
        return write_outputs(ready, info, out_dir, robot.urdf_path, world_T_canvas(scene.canvas),
                             manifest["dataset_version"], cfg.to_dict(), summary_path, animations)


def study_for_robot(model_uri: str, uri: str, manifest_path: str | os.PathLike[str], cfg: GenerateConfig,
                    settings: StudySettings, out_dir: str | os.PathLike[str],
                    summary_path: str | os.PathLike[str] | None = None, progress: Any = None,
                    recogniser_dir: str | os.PathLike[str] | None = None,
                    quality_path: str | os.PathLike[str] | None = None,
                    latent_prior_dirs: dict[str, str] | None = None) -> dict[str, Any]:
    """The feasibility study (generation/study.py) of one registered model on every dataset task;
    with ``recogniser_dir``, its generation-quality table too."""
    from trajectory_lib.evaluation.run import model_info
    from trajectory_lib.generation.study import run_study
    from trajectory_lib.model.registry import load_model

    with pinned(manifest_path) as manifest_path:  # the version stays whole while it is read
        manifest = json.loads(Path(manifest_path).read_text())
        model, meta = load_model(model_uri, uri, manifest_path=manifest_path)
        info = model_info(model_uri, uri, meta, manifest)
        scene, tip_offset = dataset_scene(manifest_path)
        result = run_study(model, info, list(meta["tasks"]), manifest_path, PandaModel(tip_offset=tip_offset), scene,
                           world_T_canvas(scene.canvas), manifest["dataset_version"], cfg, settings, out_dir,
                           summary_path, progress, recogniser_dir, quality_path,
                           {k: _latent_prior(d, meta) for k, d in (latent_prior_dirs or {}).items()})
        return {**result, "model": info}


def _latent_prior(folder: str | os.PathLike[str], meta: dict[str, Any]) -> Any:
    """The model's latent prior from its folder; refused if it is another model's."""
    from trajectory_lib.model import latent_prior

    prior = latent_prior.load(folder)
    if prior.info.get("run_id") != meta["run_id"]:
        raise ValueError(f"{folder}: the latent prior of run {prior.info.get('run_id')}, not of {meta['run_id']}")
    return prior


def fit_latent_prior(model_uri: str, uri: str, manifest_path: str | os.PathLike[str], folder: str | os.PathLike[str],
                     progress: Any = None, kind: str = "parzen", bandwidth_scale: float | None = None) -> Path:
    """The latent prior of a registered model: found in ``folder``, or fitted and saved there
    (``bandwidth_scale``: the parzen prior's, None = latent_prior.PARZEN_SCALE)."""
    from trajectory_lib.model import latent_prior
    from trajectory_lib.model.registry import load_model

    folder = Path(folder)
    if (folder / latent_prior.SIDECAR).exists():
        return folder
    with pinned(manifest_path) as manifest_path:
        model, meta = load_model(model_uri, uri, manifest_path=manifest_path)
        scale = latent_prior.PARZEN_SCALE if bandwidth_scale is None else bandwidth_scale
        prior = latent_prior.fit_for(model, str(manifest_path), progress=progress, kind=kind, bandwidth_scale=scale)
        return latent_prior.save(prior, folder, {"run_id": meta["run_id"], "model_uri": model_uri,
                                                 "dataset_version": meta["dataset_version"]})


def export_dataset(manifest_path: str | os.PathLike[str], split: str, out_dir: str | os.PathLike[str],
                   cfg: GenerateConfig, limit: int | None = None) -> dict[str, Any]:
    """The trajectories of one split of the dataset as a ROS 2 bag (+ URDF + sidecar), in shard
    order, time-parameterised like generated ones (they were validated when built)."""
    import shutil

    import h5py

    from trajectory_lib.dataset.shards import SPLITS
    from trajectory_lib.export.ros2 import TOPIC, write_bag
    from trajectory_lib.export.timing import TimingFailed, time_parameterise
    from trajectory_lib.robot.panda import denormalise_joints

    manifest_path = Path(manifest_path)
    manifest = json.loads(manifest_path.read_text())
    want = SPLITS.index(split)
    timed, rows, skipped = [], [], []
    for e in manifest["shards"]:
        with h5py.File(manifest_path.parent / e["file"], "r") as f:
            for r in np.nonzero(f["split"][:] == want)[0]:
                if limit is not None and len(rows) >= limit:
                    break
                key, task = f["key_id"][r].decode(), manifest["tasks"][int(f["label"][r])]
                try:
                    t = time_parameterise(denormalise_joints(f["joints"][r].astype(np.float64)), cfg.timing)
                except TimingFailed as exc:  # recorded, not exported: one bad row does not stop the rest
                    skipped.append({"key_id": key, "task": task, "reason": str(exc)})
                    continue
                timed.append(t)
                rows.append({"bag_index": len(rows), "key_id": key, "task": task, "duration_s": t.duration})
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bag = write_bag(out / "bag", timed)
    scene, tip_offset = dataset_scene(manifest_path)
    shutil.copyfile(PandaModel(tip_offset=tip_offset).urdf_path, out / "panda_pen.urdf")
    sidecar = {"format": "trajectory_lib.ros_export/1", "topic": TOPIC, "bag": "bag", "urdf": "panda_pen.urdf",
               "dataset_version": manifest["dataset_version"], "split": split, "timing": cfg.to_dict()["timing"],
               "drawings": rows, "skipped": skipped}
    (out / "export.json").write_text(json.dumps(sidecar, indent=2))
    return {"bag": str(bag), "sidecar": str(out / "export.json"), "n": len(rows), "skipped": len(skipped),
            "dataset_version": manifest["dataset_version"]}
