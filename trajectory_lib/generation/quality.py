"""The sources of the generation-quality table (evaluation/generation_quality.py) beside a
model's own: real drawings and closed-form baselines, each checked on the robot like the
model's drawings.

* ``real-test``: the first ``n`` original test drawings of each task in the evaluation's order
  (evaluation/commands.py), the reference and the ceiling; ``real-train``: the same from the
  train split (the floor of the Fréchet distance; memorised by definition);
* ``task-mean``: the train split's mean trajectory of the task, ``n`` times (diversity 0);
* ``pca-gaussian``: per-task mean + ``PCA_LATENT`` principal components of the train split
  (model/pca.py), the codes drawn from a diagonal Gaussian fitted to the task's train codes.

Every source's first ``n_checked`` drawings of each task go through ``make_robot_ready``
(feasibility as decoded, repair, again after repair, timing): ``feasible_after_repair``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from trajectory_lib.core.seeding import seed_int
from trajectory_lib.evaluation.generation_quality import Drawn
from trajectory_lib.evaluation.raster import render
from trajectory_lib.generation.config import GenerateConfig
from trajectory_lib.generation.generate import Generated, RobotReady, make_robot_ready
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import PandaModel, denormalise_joints

REAL = ("real-test", "real-train")
BASELINES = ("task-mean", "pca-gaussian")
PCA_LATENT = 64


@dataclass(frozen=True)
class SourceJoints:
    """One source's drawings of every task, in radians, task by task."""

    source: str
    tasks: list[str]
    joints: dict[int, np.ndarray]  # label -> (n, 512, 7) rad
    key_ids: dict[int, list[str]]
    pen_down: dict[int, np.ndarray] | None = None  # label -> (n, 512) bool: a pen head's (generate.py)


def real_joints(manifest_path: str | os.PathLike[str], split: str, n: int) -> SourceJoints:
    from trajectory_lib.evaluation.commands import choose_commands

    cs = choose_commands(manifest_path, split, n)
    by = {k: np.nonzero(cs.label == k)[0] for k in range(len(cs.tasks))}
    return SourceJoints(f"real-{split}", cs.tasks, {k: denormalise_joints(cs.x[i].astype(np.float64)) for k, i in by.items()},
                        {k: [cs.key_id[j] for j in i] for k, i in by.items()})


def baseline_joints(manifest_path: str | os.PathLike[str], n: int, seed: int, latent: int = PCA_LATENT
                    ) -> list[SourceJoints]:
    """``task-mean`` and ``pca-gaussian`` (module docstring), seeded per task."""
    from trajectory_lib.evaluation.recogniser import split_drawings
    from trajectory_lib.model.pca import fit_pca

    pca = fit_pca(manifest_path, latent)
    tasks = list(pca.meta["tasks"])
    x, label, _ = split_drawings(manifest_path, "train")
    mean, gauss = {}, {}
    with torch.no_grad():
        for k in range(len(tasks)):
            y = pca.one_hot(torch.full((n,), k))
            mean[k] = denormalise_joints(pca.decode(torch.zeros(n, pca.cfg.latent), y).numpy().astype(np.float64))
            mine = torch.as_tensor(x[label == k])
            codes = pca.encode(mine, pca.one_hot(torch.full((len(mine),), k)))[0].double()
            m, s = codes.mean(0), codes.std(0) if len(codes) > 1 else torch.zeros(codes.shape[1], dtype=torch.float64)
            gen = torch.Generator().manual_seed(seed_int(seed, tasks[k], "pca-gaussian"))
            z = (m + s * torch.randn((n, len(m)), generator=gen, dtype=torch.float64)).to(pca.W.dtype)
            gauss[k] = denormalise_joints(pca.decode(z, y).numpy().astype(np.float64))
    blank = {k: [""] * n for k in range(len(tasks))}
    return [SourceJoints("task-mean", tasks, mean, blank), SourceJoints("pca-gaussian", tasks, gauss, blank)]


def checked(source: SourceJoints, n_checked: int, seed: int, robot: PandaModel, scene: SceneConfig,
            cfg: GenerateConfig, compliance_mm: float) -> dict[int, RobotReady]:
    """The first ``n_checked`` drawings of each task made robot-ready at one pen compliance."""
    from dataclasses import replace

    feas = replace(cfg.feasibility, pen_compliance_mm=float(compliance_mm))
    out = {}
    for k, q in source.joints.items():
        pen = source.pen_down[k][:n_checked] if source.pen_down is not None else None
        gen = Generated(source.tasks[k], k, source.source, seed, q[:n_checked], source.key_ids[k][:n_checked], pen)
        out[k] = make_robot_ready(gen, robot, scene, feas, cfg.timing, cfg.repair)
    return out


def drawn(source: str, joints: dict[int, np.ndarray], readies: dict[int, RobotReady], robot: PandaModel,
          scene: SceneConfig, cfg: GenerateConfig, pen_down: dict[int, np.ndarray] | None = None) -> Drawn:
    """Rasters of every drawing (radians in) as the robot would draw it, after repair when repair
    is on (the decoder's own pen heights float a few mm over the board, which repair settles;
    the raster's pen state is the feasibility rule's), and the robot verdicts of the checked ones.
    ``pen_down`` (label -> (n, 512) bool), a decoder's own pen state, is what repair draws with."""
    from trajectory_lib.generation.repair import repair
    from trajectory_lib.robot.kinematics import BatchKinematics

    labels = sorted(joints)
    q = np.concatenate([joints[k] for k in labels])
    pens = np.concatenate([pen_down[k] for k in labels]) if pen_down is not None else [None] * len(q)
    if cfg.repair.enabled:
        kin = BatchKinematics(robot)
        q = np.stack([repair(x, kin, scene.canvas, cfg.repair, pen_down=p).joints if np.isfinite(x).all() else x
                      for x, p in zip(q, pens)])
    return Drawn(source, np.concatenate([np.full(len(joints[k]), k) for k in labels]),
                 render(q, robot, scene.canvas, normalised=False),
                 {k: [t is not None for t in r.timed] for k, r in readies.items()})


def quality_table(model_sources: dict[str, tuple[SourceJoints, dict[int, RobotReady]]], manifest_path: str | os.PathLike[str],
                  recogniser_dir: str | os.PathLike[str], keys: dict, n: int, n_checked: int, seed: int,
                  robot: PandaModel, scene: SceneConfig, cfg: GenerateConfig, compliance_mm: float,
                  progress=None) -> tuple[list[dict], dict[str, Drawn]]:
    """Rows of every source (the model's, checked by the study, and REAL + BASELINES, checked
    here) and what each drew (for the figure)."""
    from trajectory_lib.evaluation import recogniser as rec_mod
    from trajectory_lib.evaluation.generation_quality import quality_rows, reference

    rec = rec_mod.load(recogniser_dir)
    data = rec_mod.load_rasters(recogniser_dir)
    sources = dict(model_sources)
    made = [lambda: [real_joints(manifest_path, "test", n)], lambda: [real_joints(manifest_path, "train", n)],
            lambda: baseline_joints(manifest_path, n, seed)]
    for make in made:
        for s in make():
            sources[s.source] = (s, checked(s, n_checked, seed, robot, scene, cfg, compliance_mm))
            if progress:
                progress(f"generation quality: {s.source} checked on the robot")
    drawings = {name: drawn(name, s.joints, readies, robot, scene, cfg, s.pen_down)
                for name, (s, readies) in sources.items()}
    ref = reference(rec, drawings["real-test"], data["train_y"], data["train_x"])
    order = [*REAL, *model_sources, *BASELINES]
    rows = [r for name in order for r in quality_rows(drawings[name], ref, rec, keys)]
    return rows, drawings


def log_quality(uri: str, run_id: str, dataset_version: str, rows: list[dict], files: list[str]) -> None:
    """The table's ``all`` rows as metrics ``gen_<source>_<column>`` of the model's MLflow run, and
    ``files`` (its Parquet, the figure) as artifacts under ``generation_quality/<dataset_version>/``."""
    import time

    from mlflow.entities import Metric

    from trajectory_lib.evaluation.generation_quality import ALL
    from trajectory_lib.model.registry import mlflow_client

    now = int(time.time() * 1000)
    metrics = [Metric(f"gen_{r['source'].replace('-', '_')}_{col}", float(r[col]), now, 0)
               for r in rows if r["task"] == ALL
               for col in ("recognised", "diversity", "frechet", "memorisation_ratio", "feasible_after_repair")
               if np.isfinite(r[col])]
    client = mlflow_client(uri)
    client.log_batch(run_id, metrics=metrics)
    client.set_tag(run_id, "generation_quality.dataset_version", dataset_version)
    # the repository the run's record names, not the client's per-run-id cache of it (a copied
    # store with the same run ids, as the tests make, would write into the original's folder)
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    repo = get_artifact_repository(client.get_run(run_id).info.artifact_uri)
    for f in files:
        repo.log_artifact(f, f"generation_quality/{dataset_version}")
