"""The recogniser and the generation-quality metrics on real drawings.

The recogniser is trained here on the bundled sample (8 tasks x 320 real drawings) rendered
from their canvas waypoints by the rasteriser the pipeline uses; that the FK rendering of a
planned trajectory gives the same raster is checked on the tiny dataset."""

from __future__ import annotations

import numpy as np
import pytest

from trajectory_lib.core.config import RunConfig
from trajectory_lib.dataset.shards import split_of
from trajectory_lib.evaluation import generation_quality as gq
from trajectory_lib.evaluation import raster
from trajectory_lib.evaluation.recogniser import RecogniserConfig, fit_or_load, load, split_drawings, train_recogniser
from trajectory_lib.sketches.canvas import build_waypoint_set, world_T_canvas
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings

FRACTIONS = {"train": 0.8, "val": 0.1, "test": 0.1}


def _waypoint_rasters(ws, canvas) -> np.ndarray:
    """Rasters of a waypoint set's drawings from their waypoints (no IK): the reference rendering."""
    T = world_T_canvas(canvas)
    out = []
    for i in range(len(ws.key_id)):
        s, e = ws.offsets[i], ws.offsets[i + 1]
        p = (ws.points[s:e] - T[:3, 3]) @ T[:3, :3]
        out.append(raster.rasterise(raster.TipPaths(p[None], ws.pen_down[s:e][None]), canvas.size)[0])
    return np.stack(out)


@pytest.fixture(scope="module")
def sample_rasters(sample_dir, tmp_path_factory):
    """(rasters, labels, split, tasks) of every bundled drawing, split like the dataset."""
    tmp = tmp_path_factory.mktemp("sample-rasters")
    cfg = RunConfig()
    tasks = sorted(p.stem for p in (sample_dir / "simplified").glob("*.ndjson"))
    xs, ys, keys = [], [], []
    for label, cat in enumerate(tasks):
        ingest_file(sample_dir / "simplified" / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.d",
                    quarantine_out=tmp / f"{cat}.q")
        ws = build_waypoint_set(read_drawings(tmp / f"{cat}.d"), label, cfg.canvas, cfg.pen)
        xs.append(_waypoint_rasters(ws, cfg.canvas))
        ys.append(np.full(len(ws.key_id), label))
        keys += list(ws.key_id)
    return np.concatenate(xs), np.concatenate(ys), split_of(keys, FRACTIONS), tasks


@pytest.fixture(scope="module")
def trained(sample_rasters):
    x, y, split, tasks = sample_rasters
    tr, va = split == 0, split == 1
    rec = train_recogniser(x[tr], y[tr], x[va], y[va], tasks, RecogniserConfig(epochs=4))
    return rec, x, y, split, tasks


def test_the_recogniser_names_real_val_drawings_far_above_chance(trained):
    rec, x, y, split, tasks = trained
    chance = 1 / len(tasks)
    assert len(tasks) == 8 and rec.info["val_n"] >= 200
    assert rec.info["val_accuracy"] > 4 * chance, rec.info  # 0.5+ against 0.125
    assert set(rec.info["val_accuracy_per_task"]) == set(tasks)


def test_training_is_deterministic(sample_rasters):
    x, y, split, tasks = sample_rasters
    tr = np.nonzero(split == 0)[0][:256]
    a = train_recogniser(x[tr], y[tr], x[:0], y[:0], tasks, RecogniserConfig(epochs=1))
    b = train_recogniser(x[tr], y[tr], x[:0], y[:0], tasks, RecogniserConfig(epochs=1))
    for (k, va), vb in zip(a.net.state_dict().items(), b.net.state_dict().values()):
        assert np.array_equal(va.numpy(), vb.numpy()), k


def _ref(rec, x, y, split) -> gq.Reference:
    test = gq.Drawn("real-test", y[split == 2], x[split == 2])
    return gq.reference(rec, test, y[split == 0], x[split == 0])


def test_memorisation_flags_a_generator_that_returns_training_drawings(trained):
    rec, x, y, split, _ = trained
    ref = _ref(rec, x, y, split)
    tr = np.nonzero(split == 0)[0][::4]
    planted = gq.quality_rows(gq.Drawn("planted", y[tr], x[tr]), ref, rec, {})
    held_out = gq.quality_rows(gq.Drawn("val", y[split == 1], x[split == 1]), ref, rec, {})
    assert all(r["memorising"] and r["memorisation_ratio"] < 0.05 for r in planted)
    overall = held_out[-1]
    assert overall["task"] == gq.ALL and not overall["memorising"] and 0.8 < overall["memorisation_ratio"] < 1.25


def test_shuffled_labels_score_near_chance_and_true_ones_do_not(trained):
    rec, x, y, split, tasks = trained
    ref = _ref(rec, x, y, split)
    va = split == 1
    true = gq.quality_rows(gq.Drawn("val", y[va], x[va]), ref, rec, {})[-1]
    shuffled = np.random.default_rng(0).permutation(y[va])
    wrong = gq.quality_rows(gq.Drawn("shuffled", shuffled, x[va]), ref, rec, {})[-1]
    assert true["recognised"] > 0.5
    assert abs(wrong["recognised"] - 1 / len(tasks)) < 0.08, wrong["recognised"]


def test_one_drawing_repeated_has_diversity_zero_and_real_drawings_about_one(trained):
    rec, x, y, split, tasks = trained
    ref = _ref(rec, x, y, split)
    first = np.array([np.nonzero((y == k) & (split == 0))[0][0] for k in range(len(tasks))])
    same = np.repeat(first, 8)
    rows = gq.quality_rows(gq.Drawn("one each", y[same], x[same]), ref, rec, {})
    assert all(r["diversity"] == 0.0 for r in rows)
    val = gq.quality_rows(gq.Drawn("val", y[split == 1], x[split == 1]), ref, rec, {})[-1]
    assert 0.8 < val["diversity"] < 1.25
    real = gq.quality_rows(gq.Drawn("real-test", y[split == 2], x[split == 2]), ref, rec, {})
    assert all(r["diversity"] == pytest.approx(1.0) and r["frechet"] == pytest.approx(0.0, abs=1e-6) for r in real)


def test_frechet_is_zero_for_one_gaussian_and_grows_with_the_mean_shift():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(4000, 3))
    f -= f.mean(0)
    assert gq.frechet(f, f) == pytest.approx(0.0, abs=1e-9)
    shifted = f + np.array([2.0, 0.0, 0.0])
    assert gq.frechet(f, shifted) == pytest.approx(4.0, rel=1e-6)  # ||m1 - m2||^2, same covariance
    scaled = f * 2.0  # C2 = 4 C1: Tr(C1 + 4 C1 - 2 * 2 C1) = Tr(C1)
    assert gq.frechet(f, scaled) == pytest.approx(np.trace(np.cov(f, rowvar=False)), rel=1e-6)


def test_the_fk_raster_of_a_planned_trajectory_is_its_waypoints_raster(tiny_dataset):
    """Joints -> FK -> pen state from the height -> raster equals the raster of the canvas
    waypoints the trajectory was planned from (same pen-down pixels, up to a line's edge)."""
    from trajectory_lib.evaluation.commands import dataset_scene
    from trajectory_lib.robot.panda import PandaModel

    manifest, tasks = tiny_dataset
    joints, label, keys = split_drawings(manifest, "train")
    scene, tip = dataset_scene(manifest)
    fk = raster.render(joints[:6], PandaModel(tip_offset=tip), scene.canvas)
    assert fk.shape == (6, raster.RASTER_SIZE, raster.RASTER_SIZE) and (fk > 0).mean() > 0.03
    from trajectory_lib.sketches.canvas import load_waypoint_set

    ref = []
    for k, lab in zip(keys[:6], label[:6]):  # planned_batches saved each category's waypoints beside the shards
        ws = load_waypoint_set(manifest.parent.parent / f"{tasks[lab]}.npz")
        ref.append(_waypoint_rasters(ws, RunConfig().canvas)[list(ws.key_id).index(k)])
    ref = np.stack(ref)
    on_fk, on_ref = fk > 0.3, ref > 0.3
    overlap = (on_fk & on_ref).sum() / on_ref.sum()
    assert overlap > 0.9, overlap
    assert np.abs(fk - ref).mean() < 0.03


def test_a_recogniser_is_made_once_per_folder_and_read_back_equal(tiny_dataset, tmp_path):
    manifest, tasks = tiny_dataset
    cfg = RecogniserConfig(epochs=1)
    rec, folder = fit_or_load(manifest, tmp_path / "rec", cfg)
    again, same = fit_or_load(manifest, tmp_path / "rec", cfg)
    assert same == folder and again.info == rec.info and rec.info["dataset_version"]
    x = np.random.default_rng(0).random((5, cfg.size, cfg.size)).astype(np.float32)
    assert np.array_equal(rec.scores(x)[0], load(folder).scores(x)[0])
    assert not list(tmp_path.glob(".rec*"))  # no temporary left


@pytest.mark.slow
def test_a_study_with_the_latent_prior_writes_the_quality_table_of_every_source(tiny_dataset, tmp_path):
    """A really trained tiny CVAE, its latent diffusion prior fitted, saved and read back, and the
    feasibility study from test posteriors and the prior with the generation-quality table."""
    import pandas as pd

    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.evaluation.commands import dataset_scene
    from trajectory_lib.generation.config import GenerateConfig
    from trajectory_lib.generation.study import StudySettings, rate_table, run_study
    from trajectory_lib.model import latent_prior
    from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig
    from trajectory_lib.model.training import train
    from trajectory_lib.robot.panda import PandaModel

    manifest, tasks = tiny_dataset
    result = train(ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5, prior="learned"), LossConfig(),
                   TrainConfig(epochs=2, batch_size=8, block_rows=4, seed=1, threads=1, device="cpu", progress=False),
                   manifest, tmp_path / "model")
    from trajectory_lib.model.checkpoint import load_weights

    model, _ = load_weights(result.weights)
    prior = latent_prior.fit_for(model, str(manifest), latent_prior.DiffusionConfig(width=32, train_steps=60,
                                                                                    sample_steps=10))
    folder = latent_prior.save(prior, tmp_path / "prior", {"run_id": "r"})
    back = latent_prior.load(folder)
    import torch

    label = torch.full((3,), 1, dtype=torch.long)
    a = prior.sample(label, torch.Generator().manual_seed(0))
    b = back.sample(label, torch.Generator().manual_seed(0))
    assert torch.equal(a, b) and a.shape == (3, 16) and back.info["run_id"] == "r"
    fit_or_load(manifest, tmp_path / "rec", RecogniserConfig(epochs=1))
    scene, tip = dataset_scene(manifest)
    cfg = GenerateConfig.from_dict({**Catalog.load(None).generate_defaults, "animation": False})
    info = {"model": "tiny", "model_version": 1, "run_id": "r", "latent": 16, "recipe": "fit"}
    out = run_study(model, info, tasks, manifest, PandaModel(tip_offset=tip), scene, world_T_canvas(scene.canvas),
                    "v", cfg, StudySettings(n_per_task=2, sources=("test", "diffusion"), compliance_mm=(2.0,),
                                            quality_n=4), tmp_path / "study", recogniser_dir=tmp_path / "rec",
                    latent_priors={"diffusion": back})
    quality = pd.read_parquet(out["quality_table"])
    assert set(quality.source) == {"real-test", "real-train", "reconstruction", "diffusion", "task-mean", "pca-gaussian"}
    diffusion = quality[(quality.source == "diffusion") & (quality.task != "all")]
    assert len(quality) == 6 * (len(tasks) + 1) and (diffusion.n_checked == 2).all() and (diffusion.n == 4).all()
    wide = rate_table(out["rows"], out["quality"])
    assert set(wide.source) == {"test:2", "diffusion"} and wide.recognised.between(0, 1).all()
    assert (tmp_path / "study" / "samples.png").exists()
    with pytest.raises(ValueError, match="needs the model's latent prior"):
        run_study(model, info, tasks, manifest, PandaModel(tip_offset=tip), scene, world_T_canvas(scene.canvas), "v",
                  cfg, StudySettings(n_per_task=1, sources=("diffusion",), quality_n=0), tmp_path / "study2")
