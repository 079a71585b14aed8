"""The ISO 9283 evaluation on a tiny real dataset and a really trained, registered model:
FK equal to Pinocchio's, every table written and read by pandas and pyarrow alone, the dump
round-trips to the tables' values, and the same settings give the same numbers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from trajectory_lib.evaluation import run
from trajectory_lib.evaluation.commands import choose_commands
from trajectory_lib.evaluation.config import EvalConfig
from trajectory_lib.evaluation.dump import read_samples
from trajectory_lib.evaluation.sampling import Sampler
from trajectory_lib.metrics import iso9283, tables
from trajectory_lib.model import registry
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig
from trajectory_lib.model.training import train
from trajectory_lib.robot.panda import PandaModel

TINY = ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5)
LOOP = TrainConfig(epochs=2, batch_size=8, block_rows=4, seed=1, threads=2, device="cpu", progress=False)
CFG = EvalConfig(commands_per_task=3, pose_samples=6, path_samples=4, geometric_window=16, interpolation_steps=3,
                 noise_sweep=(1e-3, 1e-2))  # 0.01 is the paper's level: its conditions, not new ones


@pytest.fixture(scope="module")
def registered(tiny_dataset, tmp_path_factory) -> tuple[Path, list[str], str, str]:
    manifest, tasks = tiny_dataset
    tmp = tmp_path_factory.mktemp("eval")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    result = train(TINY, LossConfig(), LOOP, manifest, tmp / "model")
    run_id = registry.log_training(result, uri, artifact_root=tmp / "artifacts")
    registry.register(run_id, "cvae-latent16", uri)
    return manifest, tasks, uri, run_id


def test_commands_are_a_stable_choice_from_the_split(registered):
    manifest, tasks, _, _ = registered
    a, b = choose_commands(manifest, "test", 3), choose_commands(manifest, "test", 3)
    assert a.key_id == b.key_id and list(a.label) == sorted(a.label)
    assert all(n >= 1 for n in a.available.values()) and set(a.tasks) == set(tasks)
    more = choose_commands(manifest, "test", 5)
    for k in range(len(tasks)):  # a larger choice extends the smaller one
        small = [key for key, lab in zip(a.key_id, a.label) if lab == k]
        big = [key for key, lab in zip(more.key_id, more.label) if lab == k]
        assert big[:len(small)] == small


def test_evaluation_fk_equals_pinocchio(registered):
    manifest, _, uri, run_id = registered
    model, _ = registry.load_model(f"runs:/{run_id}", uri, manifest_path=manifest)
    cs = choose_commands(manifest, "test", 2)
    poses = Sampler(model, cs.canvas_R_world).poses(cs.x[:2])
    scratch = PandaModel().scratch()
    for c in range(2):
        for i in range(0, 512, 37):
            p_ref, R_ref = scratch.tip_pose(poses.joints[c, i])
            assert np.linalg.norm(poses.tip[c, i] - p_ref) < 2e-6  # float32 FK
            beta, gamma = iso9283.pen_tilt_angles(R_ref[:, 2][None], cs.canvas_R_world)
            assert abs(poses.tilt[c, i, 0] - beta[0]) < 1e-5 and abs(poses.tilt[c, i, 1] - gamma[0]) < 1e-5


def test_every_table_written_read_back_and_the_dump_round_trips(registered, tmp_path):
    manifest, tasks, uri, run_id = registered
    part = run.evaluate_part(f"runs:/{run_id}", uri, manifest, CFG, tmp_path / "part", dump=True)
    result = run.publish([part], lambda n: tmp_path / "metrics" / f"{n}.parquet",
                         lambda n: tmp_path / "figures" / f"{n}.png", tmp_path / "samples.h5")
    assert set(result["tables"]) == set(tables.SCHEMAS)
    for name, path in result["tables"].items():
        schema = pq.read_schema(path)
        assert [f.name for f in schema] == [f.name for f in tables.SCHEMAS[name]]
        meta = tables.read_metadata(path)
        assert meta["table"] == name and meta["models"][0]["run_id"] == run_id
        assert meta["dataset_version"] and meta["settings"]["pose_samples"] == 6
        assert len(pd.read_parquet(path)) > 0 or name == "loss_comparison"  # one loss: nothing to compare
    t2_schema = pq.read_schema(result["tables"]["table2"])
    assert t2_schema.field("path_accuracy_cm_mean").metadata[b"unit"] == b"cm"
    assert pq.read_schema(result["tables"]["pose_steps"]).field("ap_beta_rad").metadata[b"unit"] == b"rad"
    for name in result["figures"]:
        assert Path(result["figures"][name]).stat().st_size > 5_000
    paths = pd.read_parquet(result["tables"]["paths"])
    steps = pd.read_parquet(result["tables"]["pose_steps"])
    n_cmd = {s: len(choose_commands(manifest, s, 3)) for s in ("test", "train")}
    # 3 conditions on test, clean on train; the sweep's 2 new ones on test (path rows only)
    assert len(paths) == 5 * n_cmd["test"] + n_cmd["train"]
    assert len(steps) == 512 * (3 * n_cmd["test"] + n_cmd["train"])
    sweep = pd.read_parquet(result["tables"]["noise_sweep"])
    assert set(sweep.noise) == {"gaussian", "uniform"} and (sweep.split == "test").all()
    for kind, paper in (("gaussian", "gaussian"), ("uniform", "uniform")):
        curve = sweep[sweep.noise == kind].sort_values("level")
        assert list(curve.level) == [0.0, 1e-3, 1e-2] and list(curve.condition) == ["clean", f"{kind}_0.001", paper]
        assert (curve.n_commands == n_cmd["test"]).all()
        want = paths[(paths.split == "test") & (paths.condition == paper)].path_accuracy_cm.mean()
        assert curve.path_accuracy_cm_mean.iloc[-1] == pytest.approx(want)
    assert "eval_noise_sweep" in result["figures"]
    t2 = pd.read_parquet(result["tables"]["table2"])
    assert set(t2.task) == set(tasks) and (t2.n_commands >= 1).all()
    assert (t2.best_epoch >= 1).all() and (t2.epochs_run == 2).all()
    clean = paths[(paths.split == "test") & (paths.condition == "clean")]
    assert clean.path_accuracy_geometric_cm.notna().all()
    assert paths[paths.condition != "clean"].path_accuracy_geometric_cm.isna().all()
    assert paths[paths.split == "train"].path_accuracy_geometric_cm.isna().all()  # the main split only
    # the geometric and time-step pairings differ but measure the same paths
    assert (clean.path_accuracy_geometric_cm > 0).all() and (clean.path_accuracy_cm > 0).all()

    # the dump recomputes the tables' values
    s = read_samples(result["dump"], "cvae-latent16", "test", "clean")
    acc = 100 * iso9283.pose_accuracy(np.moveaxis(s.path.tip, 1, 0), s.command.tip).max(axis=1)
    rep = 100 * iso9283.pose_repeatability(np.moveaxis(s.path.tip, 1, 0)).max(axis=1)
    np.testing.assert_allclose(acc, clean.path_accuracy_cm.to_numpy(), rtol=1e-12)
    np.testing.assert_allclose(rep, clean.path_repeatability_cm.to_numpy(), rtol=1e-12)
    ap = 100 * iso9283.pose_accuracy(np.moveaxis(s.pose.tip, 1, 0), s.command.tip)
    st = steps[(steps.split == "test") & (steps.condition == "clean")]
    np.testing.assert_allclose(ap.reshape(-1), st.ap_p_cm.to_numpy(), rtol=1e-12)
    assert s.pose.joints.shape == (len(clean), 6, 512, 7) and s.key_id == list(clean.key_id)

    # the same settings give the same numbers; another seed other samples
    again = pd.read_parquet(run.evaluate_part(f"runs:/{run_id}", uri, manifest, CFG, tmp_path / "again") / "paths.parquet")
    pd.testing.assert_frame_equal(again, paths, check_dtype=False)
    other = run.evaluate_part(f"runs:/{run_id}", uri, manifest, replace(CFG, seed=1), tmp_path / "other")
    assert not np.allclose(pd.read_parquet(other / "paths.parquet").path_accuracy_cm, paths.path_accuracy_cm)
    # the promotion score is the mean val path accuracy of the same protocol
    score, details = run.path_accuracy_score(f"runs:/{run_id}", uri, manifest, CFG)
    assert score > 0 and details["split"] == "val" and details["commands"] >= len(tasks)


def test_evaluating_one_family_keeps_the_others_rows(registered, tiny_dataset, tmp_path):
    manifest, tasks, uri, run_id = registered
    other = train(replace(TINY, latent=32), LossConfig(), replace(LOOP, epochs=1), manifest, tmp_path / "m32")
    run32 = registry.log_training(other, uri, artifact_root=tmp_path / "artifacts")
    registry.register(run32, "cvae-latent32", uri)
    quick = replace(CFG, conditions=("clean",), compare_split=None, noise_sweep=())
    table = lambda n: tmp_path / "metrics" / f"{n}.parquet"  # noqa: E731
    figure = lambda n: tmp_path / "figures" / f"{n}.png"  # noqa: E731
    p16 = run.evaluate_part(f"runs:/{run_id}", uri, manifest, quick, tmp_path / "p16", log_to_run=False)
    p32 = run.evaluate_part(f"runs:/{run32}", uri, manifest, quick, tmp_path / "p32", log_to_run=False)
    run.publish([p16, p32], table, figure, figures=False)
    again = run.publish([p32], table, figure)  # only latent 32 again: latent 16 stays
    # the figures drawn are of the part published now, named by its own model
    assert {k for k in again["figures"] if k.startswith(("eval_paths", "eval_joints"))} == {
        "eval_paths_cvae-latent32", "eval_joints_cvae-latent32"}
    t2 = pd.read_parquet(table("table2"))
    assert set(t2.model) == {"cvae-latent16", "cvae-latent32"} and len(t2) == 2 * len(tasks)
    assert {m["model"] for m in tables.read_metadata(table("paths"))["models"]} == {"cvae-latent16", "cvae-latent32"}
    # other settings: the tables hold this evaluation only
    other_cfg = replace(quick, seed=5)
    p32b = run.evaluate_part(f"runs:/{run32}", uri, manifest, other_cfg, tmp_path / "p32b", log_to_run=False)
    run.publish([p32b], table, figure, figures=False)
    assert set(pd.read_parquet(table("table2")).model) == {"cvae-latent32"}


def test_command_paths_from_the_val_split_give_every_table_and_figure(registered, tmp_path):
    """evaluate --split val: the tables are of val's command paths and the figures are drawn from
    them (the accuracy bars once asked for test's rows and found none)."""
    manifest, _, uri, run_id = registered
    cfg = replace(CFG, split="val", compare_split=None, conditions=("clean",), noise_sweep=(), refine_steps=0)
    part = run.evaluate_part(f"runs:/{run_id}", uri, manifest, cfg, tmp_path / "part", log_to_run=False)
    result = run.publish([part], lambda n: tmp_path / "metrics" / f"{n}.parquet",
                         lambda n: tmp_path / "figures" / f"{n}.png")
    assert set(pd.read_parquet(result["tables"]["table2"]).split) == {"val"}
    assert Path(result["figures"]["eval_bars"]).stat().st_size > 0


def test_a_refined_family_scores_the_same_model_with_refined_codes(registered, tmp_path):
    manifest, tasks, uri, run_id = registered
    quick = replace(CFG, conditions=("clean",), compare_split=None, interpolation_steps=2, noise_sweep=())
    plain = run.evaluate_part(f"runs:/{run_id}", uri, manifest, quick, tmp_path / "plain", log_to_run=False)
    part = run.evaluate_part(f"runs:/{run_id}", uri, manifest, replace(quick, refine_steps=40), tmp_path / "part")
    assert run.parts_of(plain) == [plain]  # refine_steps 0: the encoder's posterior only
    parts = run.parts_of(part)
    assert parts == [part, part / "refined"]
    # the model's own family is unchanged by the refinement beside it
    pd.testing.assert_frame_equal(pd.read_parquet(part / "paths.parquet"), pd.read_parquet(plain / "paths.parquet"))
    result = run.publish(parts, lambda n: tmp_path / "metrics" / f"{n}.parquet",
                         lambda n: tmp_path / "figures" / f"{n}.png")
    t2 = pd.read_parquet(result["tables"]["table2"])
    assert set(t2.model) == {"cvae-latent16", "cvae-latent16+refined"} and set(t2.run_id) == {run_id}
    assert set(t2.recipe) == {"paper", "paper+refined"}
    rec = pd.read_parquet(result["tables"]["reconstruction"])
    amortized, refined = (rec[rec.model == m] for m in ("cvae-latent16", "cvae-latent16+refined"))
    assert list(amortized.key_id) == list(refined.key_id)  # the same commands, in the same order
    # the paper recipe's loss is the joint MAE (+ KL): what the refinement lowers, command by command
    assert (refined.joint_mae_normalised.to_numpy() < amortized.joint_mae_normalised.to_numpy()).all()
    assert "eval_paths_cvae-latent16+refined" in result["figures"]
    logged = run.log_evaluation(result, parts, uri)
    assert list(logged) == [run_id]  # one run holds both families' rows and figures
    assert f"evaluation/{result['dataset_version']}/eval_paths_cvae-latent16+refined.png" in logged[run_id]
    metrics = registry.mlflow_client(uri).get_run(run_id).data.metrics
    assert "eval_refined_test_clean_path_accuracy_cm" in metrics and "eval_test_clean_path_accuracy_cm" in metrics
    assert registry.mlflow_client(uri).get_run(run_id).data.tags["eval.refine"] == "refined: 40 Adam steps at 0.05"


def test_a_pca_baseline_brings_the_task_mean_family_which_ignores_its_input(registered, tmp_path):
    """The per-task mean trajectory (knowing only the task) is scored beside the pca baseline it
    comes from: the same path accuracy whatever the noise, zero repeatability, its own family."""
    from trajectory_lib.model.pca import fit_pca, save

    manifest, tasks, uri, _ = registered
    weights, sidecar = save(fit_pca(manifest, 4), tmp_path / "pca")
    pca_run = registry.log_baseline(weights, sidecar, uri, artifact_root=tmp_path / "artifacts")
    registry.register(pca_run, "pca-latent4", uri)
    cfg = replace(CFG, compare_split=None, noise_sweep=(1e-3,))
    part = run.evaluate_part(f"runs:/{pca_run}", uri, manifest, cfg, tmp_path / "part")
    assert run.parts_of(part) == [part, part / run.TASK_MEAN]
    result = run.publish(run.parts_of(part), lambda n: tmp_path / "metrics" / f"{n}.parquet",
                         lambda n: tmp_path / "figures" / f"{n}.png")
    paths = pd.read_parquet(result["tables"]["paths"])
    mean = paths[paths.model == run.TASK_MEAN]
    assert set(mean.recipe) == {run.TASK_MEAN} and set(mean.latent) == {0} and set(mean.run_id) == {pca_run}
    by_condition = mean.groupby("condition").path_accuracy_cm.apply(list)
    assert len(by_condition) == 5  # clean, the paper's two, the sweep's two
    assert all(v == by_condition["clean"] for v in by_condition)  # the input never reaches it
    assert (mean.path_repeatability_cm < 1e-6).all()
    pca = paths[(paths.model == "pca-latent4") & (paths.condition == "clean")]
    assert pca.path_accuracy_cm.mean() < mean[mean.condition == "clean"].path_accuracy_cm.mean()
    sweep = pd.read_parquet(result["tables"]["noise_sweep"])
    assert set(sweep.model) == {"pca-latent4", run.TASK_MEAN}
    metrics = registry.mlflow_client(uri).get_run(pca_run).data.metrics
    assert "eval_task_mean_test_clean_path_accuracy_cm" in metrics
