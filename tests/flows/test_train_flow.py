"""train / retrain on a real Prefect API and a real MLflow registry (SQLite under the data root)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from flows.build_dataset import build_dataset
from flows.train import NoDataset, retrain, train
from trajectory_lib.core.catalog import Catalog

from tests.flows.conftest import CATS, SPLIT


def _uri(root: Path) -> str:
    return f"sqlite:///{root / '06_models' / 'mlflow.db'}"


def test_train_registers_a_champion_and_retrain_acts_only_on_a_changed_dataset(built, fixtures_dir, tmp_path):
    from mlflow import MlflowClient

    from trajectory_lib.model.registry import get_champion, load_model

    root = built
    first = train(latents=[16], epochs=2, data_root=str(root))  # the catalog's recipe (fit) and the pca baseline
    m, base = first["models"]
    assert m["name"] == "cvae-latent16-fit" and m["version"] == 1 and m["promote"] and m["reason"] == "no champion yet"
    assert base["name"] == "pca-latent16" and base["version"] == 1 and base["promote"]
    assert Path(m["loss_curve"]).stat().st_size > 5_000 and m["epochs_run"] == 2
    champion = get_champion("cvae-latent16-fit", _uri(root))
    assert champion["version"] == 1 and champion["tags"]["dataset_version"] == first["dataset_version"]
    manifest = Catalog.load(root).path("shard_manifest", format="simplified")
    model, meta = load_model("models:/cvae-latent16-fit@champion", _uri(root), manifest_path=manifest)
    assert meta["tasks"] == CATS and meta["model_config"]["latent"] == 16 and meta["recipe"] == "fit"
    pca, pca_meta = load_model("models:/pca-latent16@champion", _uri(root), manifest_path=manifest)
    assert pca_meta["format"] == "trajectory_lib.pca/1" and pca.cfg.latent == 16

    again = train(latents=[16], epochs=2, data_root=str(root))  # cached: nothing new
    assert again["models"][0]["version"] == 1 and again["models"][0]["reason"] == "already the champion"
    same = retrain(latents=[16], epochs=2, data_root=str(root))
    assert same["trained"] == 0 and [u["action"] for u in same["unchanged"]] == ["none", "none"]
    client = MlflowClient(_uri(root))
    assert len(client.search_model_versions("name='cvae-latent16-fit'")) == 1

    # a new dataset version: the retrain trains a challenger and records the decision
    build_dataset(source=str(fixtures_dir), categories=CATS, per_class=20, data_root=str(root),
                  overrides=SPLIT)
    changed = retrain(latents=[16], epochs=2, data_root=str(root))
    assert changed["trained"] == 2 and changed["dataset_version"] != first["dataset_version"]
    c, _ = changed["models"]
    assert c["version"] == 2 and c["champion_version"] == 1 and c["champion_score"] is not None
    assert c["promote"] == (c["challenger_score"] < c["champion_score"])
    tags = client.get_run(c["run_id"]).data.tags
    assert tags["promotion.promote"] == str(c["promote"]) and "path accuracy" in tags["promotion.rule"]
    assert get_champion("cvae-latent16-fit", _uri(root))["version"] == (2 if c["promote"] else 1)


def test_cli_evaluate_writes_every_table_and_figure_and_prints_table_2(built, tmp_path, capsys):
    import pandas as pd
    import pyarrow.parquet as pq
    from mlflow import MlflowClient

    from flows.cli import main
    from trajectory_lib.metrics.tables import SCHEMAS, read_metadata

    root = built
    train(latents=[16, 32], epochs=1, data_root=str(root))
    capsys.readouterr()
    dump = tmp_path / "samples.h5"
    assert main(["run", "evaluate", "--data-root", str(root), "--dump-samples", str(dump)]) == 0
    out = capsys.readouterr().out
    assert "Table 2 (fit recipe, test command paths)" in out and "Model 16" in out and "Model 32" in out
    assert "Table 2 (pca recipe, test command paths)" in out and "Families side by side" in out
    assert "Table 2 (fit+refined recipe, test command paths)" in out and "+refined families: the same models" in out
    assert "(4.84 ± 3.22)" in out  # the paper's Task 1, Model 16 beside ours
    assert "50,000 drawings" in out and "not evaluated (no champion): cvae-latent16, " in out
    assert "cvae-latent64-fit" in out.split("not evaluated (no champion):")[1]
    catalog = Catalog.load(root)
    for name in SCHEMAS:
        path = catalog.path("metric_tables", table=name)
        table = pq.read_table(path)  # pyarrow alone
        assert table.schema.names == SCHEMAS[name].names
        assert {m["model"] for m in read_metadata(path)["models"]} == {
            "cvae-latent16-fit", "cvae-latent32-fit", "cvae-latent16-fit+refined", "cvae-latent32-fit+refined",
            "pca-latent16", "pca-latent32", "task-mean"}  # the linear code has no encoder to refine
    t2 = pd.read_parquet(catalog.path("metric_tables", table="table2"))  # pandas alone
    assert set(t2.latent) == {0, 16, 32} and set(t2.task) == set(CATS)
    assert set(t2.recipe) == {"fit", "fit+refined", "pca", "task-mean"}  # task-mean: once, not per pca size
    assert "Noise sweep: path accuracy AP" in out and "Table 2 (task-mean" not in out
    for fig in ("eval_bars", "eval_paths_cvae-latent16-fit", "eval_joints_cvae-latent32-fit",
                "eval_interpolation_cvae-latent16-fit", "eval_paths_pca-latent16", "eval_paths_cvae-latent16-fit+refined",
                "eval_noise_sweep"):
        assert catalog.path("figures", name=fig).stat().st_size > 5_000
    assert dump.stat().st_size > 10_000
    champion_run = MlflowClient(_uri(root)).get_model_version_by_alias("cvae-latent16-fit", "champion").run_id
    metrics = MlflowClient(_uri(root)).get_run(champion_run).data.metrics
    assert metrics["eval_test_clean_path_accuracy_cm"] > 0 and metrics["eval_refined_test_clean_path_accuracy_cm"] > 0
    _the_evaluation_is_in_the_prefect_and_mlflow_uis(root, t2, champion_run, tmp_path)


def _the_evaluation_is_in_the_prefect_and_mlflow_uis(root: Path, t2, champion_run: str, tmp_path: Path) -> None:
    """Table 2 as Prefect artifacts of the evaluate flow run (the table's values are
    table2.parquet's), and each model's rows, figures and settings as artifacts of its MLflow run."""
    import pandas as pd
    from mlflow import MlflowClient

    from tests.prefect_artifacts import latest_artifact

    table, flow_name, rows = latest_artifact("table2-simplified", root)
    assert flow_name == "evaluate" and table.type == "table"
    clean = t2[(t2.split == "test") & (t2.condition == "clean")]
    assert len(rows) == len(clean) > 0
    for r in rows:
        want = clean[(clean.model == r["model"]) & (clean.task == r["task"].split(" (", 1)[1][:-1])].iloc[0]
        for col in ("path_accuracy_cm_mean", "path_accuracy_cm_std", "path_repeatability_cm_mean",
                    "path_repeatability_cm_std"):
            assert r[col] == float(want[col]), (r, col)
    task1_16 = [r for r in rows if r["latent"] == 16 and r["task"].startswith("Task 1 ")]
    assert task1_16 and all(r["paper_accuracy_cm_mean"] == 4.84 for r in task1_16)  # the paper's beside ours
    md, flow_name, text = latest_artifact("table2-simplified-report", root)
    assert flow_name == "evaluate" and md.type == "markdown" and "(4.84 ± 3.22)" in text
    # MLflow: the champion's run holds its share of the evaluation
    client = MlflowClient(_uri(root))
    version = json.loads(_manifest_of(root).read_text())["dataset_version"]
    names = {Path(a.path).name for a in client.list_artifacts(champion_run, f"evaluation/{version}")}
    assert {"table2.parquet", "paths.parquet", "pose_steps.parquet", "settings.json", "eval_bars.png",
            "eval_paths_cvae-latent16-fit.png", "eval_joints_cvae-latent16-fit.png",
            "eval_paths_cvae-latent16-fit+refined.png"} <= names, names
    assert not any("latent32" in n for n in names)  # another model's figures stay on its own run
    local = client.download_artifacts(champion_run, f"evaluation/{version}/table2.parquet", str(tmp_path))
    mine = pd.read_parquet(local)
    assert set(mine.run_id) == {champion_run} and len(mine) == (t2.run_id == champion_run).sum()


def test_evaluate_without_models_says_so(built, capsys):
    from flows.cli import main

    assert main(["run", "evaluate", "--data-root", str(built)]) == 1
    assert "run `flow run train` first" in capsys.readouterr().err


def test_train_without_a_dataset_says_so(prefect_api, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(NoDataset, match="run `flow run build-dataset` first"):
        train(latents=[16], epochs=1, data_root=str(tmp_path / "empty"))


def test_cli_generate_writes_bag_table_figure_and_prints_the_rate(trained, capsys):
    import pandas as pd

    from flows.cli import main
    from trajectory_lib.export.ros2 import read_bag

    root = trained  # cvae-latent16-fit v1, the champion
    capsys.readouterr()
    assert main(["run", "generate", "--task", CATS[0], "--n", "3", "--latent", "16", "--data-root", str(root)]) == 0
    out = capsys.readouterr().out
    # the default prior is the catalog's generate.prior: the Parzen window on the model's train codes
    assert f"cvae-latent16-fit v1: {CATS[0]} (parzen, seed 0, as decoded): " in out and " of 3 feasible (" in out
    assert f"cvae-latent16-fit v1: {CATS[0]} (parzen, seed 0, after repair): " in out
    catalog = Catalog.load(root)
    run_dir = catalog.path("generation_run", model="cvae-latent16-fit", task=CATS[0].replace(" ", "_"), source="parzen", seed=0)
    side = json.loads((run_dir / "generation.json").read_text())
    assert len(side["drawings"]) == 3 and (run_dir / "generated.png").exists() and (run_dir / "panda_pen.urdf").exists()
    # the robot drawing: a GIF for the first exported drawing (the test catalog's animation.per_task: 1)
    assert len(side["animations"]) == min(1, side["summary"]["feasible"]), side["animations"]
    assert all((run_dir / a).read_bytes()[:6] == b"GIF89a" for a in side["animations"])
    assert ("animation of the robot drawing: " in out) == bool(side["animations"])
    assert len(list(read_bag(run_dir / "bag"))) == side["summary"]["feasible"]
    # the model's own p(z | y) stays selectable
    assert main(["run", "generate", "--task", CATS[0], "--n", "3", "--latent", "16", "--prior", "model",
                 "--data-root", str(root)]) == 0
    assert f"cvae-latent16-fit v1: {CATS[0]} (prior, seed 0, after repair): " in capsys.readouterr().out
    summary = pd.read_parquet(catalog.path("metric_tables", table="feasibility"))
    assert list(summary.task) == [CATS[0]] * 4 and list(summary.n) == [3] * 4 and sorted(summary.repair) == [False, False, True, True]
    assert sorted(set(summary.source)) == ["parzen", "prior"]
    # the feasibility study: every task x source x repair x compliance, one bag of the feasible ones
    assert main(["run", "generate", "--all-tasks", "--n", "2", "--quality-n", "6", "--latent", "16",
                 "--data-root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "feasibility of cvae-latent16-fit v1 (fit): rate per task" in out and "repaired 8 mm" in out
    assert "generation quality of cvae-latent16-fit v1: what each source draws" in out and "recognised" in out
    summary = pd.read_parquet(catalog.path("metric_tables", table="feasibility"))
    study = summary[summary.source.isin(["test:2", "prior", "parzen"])]
    # the generate run's two rows (same run, task, source, seed, repair, compliance) are replaced by the study's
    assert len(study) == len(CATS) * 3 * 2 * 2 and len(summary) == len(study)
    assert set(study.pen_compliance_mm) == {2.0, 8.0} and (study.n == 2).all()
    study_dir = catalog.path("feasibility_study", model="cvae-latent16-fit", seed=0)
    side = json.loads((study_dir / "study.json").read_text())
    exported = study[(study.source == "test:2") & study.repair & (study.pen_compliance_mm == 2.0)].feasible.sum()
    assert len(side["exported"]) == exported == len(list(read_bag(study_dir / "bag")))
    assert all((study_dir / f"feasibility_{s}.png").exists() for s in ("test", "prior", "parzen"))
    drawn = {t for t in CATS if study[(study.task == t) & (study.source == "test:2") & study.repair
                                      & (study.pen_compliance_mm == 2.0)].feasible.sum() > 0}
    assert len(side["animations"]) == len(drawn)  # one per task with an exported drawing
    per = pd.read_parquet(study_dir / "drawings.parquet")
    assert len(per) == len(CATS) * 3 * 2 * 2 and per.bag_index.notna().sum() == exported
    from tests.prefect_artifacts import latest_artifact

    art, flow_name, rows = latest_artifact("feasibility-study-simplified", root)
    assert flow_name == "feasibility" and {r["task"] for r in rows} == set(CATS)
    assert {r["source"] for r in rows} == {"test:2", "prior", "parzen"} and "repaired 8 mm" in rows[0]
    art, flow_name, rows = latest_artifact("feasibility-simplified", root)
    assert flow_name == "generate" and {r["task"] for r in rows} == {CATS[0]} and {r["n"] for r in rows} == {3}
    # the generation-quality table: every source x task (+ all), scored by the dataset's recogniser
    quality = pd.read_parquet(catalog.path("metric_tables", table="generation_quality"))
    sources = {"real-test", "real-train", "reconstruction", "prior", "parzen", "task-mean", "pca-gaussian"}
    assert set(quality.source) == sources and len(quality) == len(sources) * (len(CATS) + 1)
    mine = quality[quality.task != "all"]
    assert (mine[mine.source != "real-test"].n == 6).all() and (mine.n_checked == 2).all()
    assert (quality[quality.source == "task-mean"].diversity == 0).all()
    assert quality[quality.source == "real-train"].memorising.all()
    assert quality.feasible_after_repair.between(0, 1).all() and quality.recognised.between(0, 1).all()
    assert (study_dir / "generation_quality.parquet").exists() and (study_dir / "samples.png").exists()
    art, flow_name, rows = latest_artifact("generation-quality-simplified", root)
    assert flow_name == "feasibility" and {r["source"] for r in rows} == sources
    from trajectory_lib.model.registry import get_champion, mlflow_client, tracking_uri

    client = mlflow_client(tracking_uri(catalog.path("model_registry")))
    run = client.get_run(get_champion("cvae-latent16-fit", tracking_uri(catalog.path("model_registry")))["run_id"])
    assert 0 <= run.data.metrics["gen_prior_recognised"] <= 1
    version = quality.dataset_version.iloc[0]
    assert {a.path for a in client.list_artifacts(run.info.run_id, f"generation_quality/{version}")} == {
        f"generation_quality/{version}/generation_quality.parquet", f"generation_quality/{version}/samples.png"}
    scorer = client.search_runs([client.get_experiment_by_name("recogniser").experiment_id])
    assert len(scorer) == 1 and scorer[0].data.tags["dataset_version"] == version
    assert 0 < scorer[0].data.metrics["val_accuracy"] <= 1
    assert main(["run", "generate", "--all-tasks", "--sources", "tests", "--data-root", str(root)]) == 2
    assert "sources ['tests']: must be some of" in capsys.readouterr().err
    assert main(["run", "generate", "--task", CATS[0], "--prior", "gaussian", "--data-root", str(root)]) == 2
    assert "generate.prior = 'gaussian': must be one of ['parzen', 'model', 'diffusion']" in capsys.readouterr().err
    assert main(["run", "generate", "--task", "not a task", "--latent", "16", "--data-root", str(root)]) == 1
    assert "is not one of the model's tasks" in capsys.readouterr().err
    assert main(["export", "ros", "--data-root", str(root), "--limit", "2"]) == 0
    assert "2 test trajectories of dataset" in capsys.readouterr().out


def test_a_deleted_weights_file_is_one_line_for_evaluate_and_generate_and_registry_check_names_it(trained, capsys):
    from mlflow import MlflowClient

    from flows.cli import main

    from trajectory_lib.model.registry import get_champion

    root = trained
    capsys.readouterr()
    assert main(["registry", "check", "--data-root", str(root)]) == 0
    out = capsys.readouterr().out
    assert "ok      cvae-latent16-fit v1 @champion" in out and "1 version(s), all whole" in out
    run_id = get_champion("cvae-latent16-fit", _uri(root))["run_id"]
    artifacts = MlflowClient(_uri(root)).get_run(run_id).info.artifact_uri.removeprefix("file://")
    (Path(artifacts) / "model" / "model.safetensors").unlink()
    for argv in (["run", "evaluate", "--models", "16", "--recipe", "fit"], ["run", "generate", "--task", CATS[0], "--latent", "16"]):
        assert main([*argv, "--data-root", str(root)]) == 1
        stderr = capsys.readouterr().err
        err = [line for line in stderr.splitlines() if line.startswith("flow: ")]
        assert len(err) == 1 and "cvae-latent16-fit" in err[0] and "model.safetensors is missing" in err[0], err
        assert "Traceback" not in stderr, stderr[-2000:]  # Prefect's log keeps its line, not the traceback
    assert main(["registry", "check", "--data-root", str(root)]) == 1
    out = capsys.readouterr().out
    assert "PROBLEM cvae-latent16-fit v1 @champion" in out and "model.safetensors is missing" in out
    assert "1 with problems, 1 of them behind an alias" in out


def test_two_identical_trainings_at_once_make_one_training_and_one_version(built, tmp_path):
    """Two `flow run train` of the same families on one data root: the second waits for the first
    (one line), then reuses the versions it registered; no error, one registry version of the
    CVAE and one of the pca baseline. The first is paused (SIGSTOP) while it holds its training's
    lock until the second says it waits, so the overlap is certain whatever the machine's speed."""
    import fcntl
    import signal
    import subprocess
    import sys
    import time

    from mlflow import MlflowClient

    root = built
    cmd = [sys.executable, "-m", "flows.cli", "run", "train", "--latent", "16", "--recipe", "fit,pca", "--epochs",
           "8", "--data-root", str(root)]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def held() -> bool:  # the first training holds its folder's lock
        for lock in root.glob("06_models/*/cvae_fit_latent16_*/.register.lock"):
            with open(lock) as f:
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    fcntl.flock(f, fcntl.LOCK_UN)
                except BlockingIOError:
                    return True
        return False

    deadline = time.time() + 120
    while not held() and first.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert held(), "the first training never took its lock"
    os.kill(first.pid, signal.SIGSTOP)
    log = tmp_path / "second.log"
    try:
        with open(log, "w") as out:
            second = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True)
            deadline = time.time() + 300
            while "waiting for it to finish" not in log.read_text() and second.poll() is None \
                    and time.time() < deadline:
                time.sleep(0.2)
    finally:
        os.kill(first.pid, signal.SIGCONT)
    out_first = first.communicate(timeout=600)[0]
    second.wait(timeout=600)
    said = log.read_text()
    assert first.returncode == 0 and second.returncode == 0, out_first[-2000:] + said[-2000:]
    assert "an identical training (same configuration and dataset) holds" in said and "waiting for it to finish" in said
    assert "reusing cvae-latent16-fit v1" in said and "reusing cvae-latent16-fit" not in out_first
    client = MlflowClient(_uri(root))
    assert len(client.search_model_versions("name='cvae-latent16-fit'")) == 1
    # the baseline too: one version, whichever run fits it first. A fit takes milliseconds, so the
    # other finds it done (a cache hit) or, at once, waits and reuses its version (the lock path:
    # test_an_identical_pca_fit_waits_for_the_one_under_way_and_reuses_its_version)
    assert len(client.search_model_versions("name='pca-latent16'")) == 1
    pca_lines = [line for line in (out_first + said).splitlines() if "fit-pca[latent16]" in line]
    assert any("reusing pca-latent16 v1" in line or "Cached(type=COMPLETED)" in line for line in pca_lines), pca_lines


def test_kill_9_mid_training_then_a_rerun_resumes_to_the_uninterrupted_weights(trained, tmp_path):
    """`flow run train` killed (SIGKILL, the whole process group) mid-training: the registry keeps
    its one version and its champion; the rerun resumes from the last checkpoint and ends with
    weights bit-equal to an uninterrupted training, and registers exactly one more version."""
    import re
    import signal
    import subprocess
    import sys
    import time

    from mlflow import MlflowClient
    from safetensors.torch import load_file

    from tasks.train import train_configs
    from trajectory_lib.model.checkpoint import CHECKPOINT, read_checkpoint_state
    from trajectory_lib.model.training import train as train_library

    root = trained  # cvae-latent16-fit v1, the champion
    client = MlflowClient(_uri(root))
    assert int(client.get_model_version_by_alias("cvae-latent16-fit", "champion").version) == 1
    cmd = [sys.executable, "-m", "flows.cli", "run", "train", "--latent", "16", "--recipe", "fit", "--epochs", "8",
           "--data-root", str(root)]
    before = set(root.glob("06_models/*/cvae_fit_latent16_*"))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline, ckpt = time.time() + 180, None
    while ckpt is None and time.time() < deadline and proc.poll() is None:
        for folder in set(root.glob("06_models/*/cvae_fit_latent16_*")) - before:  # this training's
            c = folder / CHECKPOINT
            if c.exists() and read_checkpoint_state(c)["epoch"] >= 2:
                ckpt = c
        time.sleep(0.05)
    assert ckpt is not None and proc.poll() is None, "the training ended before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    killed_at = read_checkpoint_state(ckpt)["epoch"]
    assert 2 <= killed_at < 8
    assert [int(v.version) for v in client.search_model_versions("name='cvae-latent16-fit'")] == [1]
    assert int(client.get_model_version_by_alias("cvae-latent16-fit", "champion").version) == 1
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    epochs = [int(e) for e in re.findall(r"latent 16 fit, epoch (\d+) ", rerun.stdout + rerun.stderr)]
    assert epochs and epochs[0] > killed_at - 1, epochs[:5]  # resumed, not restarted
    assert sorted(int(v.version) for v in client.search_model_versions("name='cvae-latent16-fit'")) == [1, 2]
    # the uninterrupted reference: the same configuration on the same dataset, in one go
    model_cfg, loss_cfg, loop = train_configs(Catalog.load(root).train_defaults, 16, "fit", 8)
    ref = train_library(model_cfg, loss_cfg, loop, _manifest_of(root), tmp_path / "reference", recipe="fit")
    a, b = load_file(str(ckpt.parent / "model.safetensors")), load_file(str(ref.weights))
    assert a.keys() == b.keys() and all(torch_equal(a[k], b[k]) for k in a)


def _manifest_of(root: Path) -> Path:
    return Catalog.load(root).path("shard_manifest", format="simplified")


def torch_equal(x, y) -> bool:
    import torch

    return bool(torch.equal(x, y))


def test_kill_9_between_registering_and_promoting_leaves_a_consistent_registry(trained, capsys):
    """Killed after its version is registered and before the champion moves: the registry holds
    the new, whole version, the old champion, and `flow registry check` passes; the rerun
    (a cache hit on the finished training) promotes by the rule without a third version."""
    import signal
    import sqlite3
    import subprocess
    import sys
    import time

    from mlflow import MlflowClient

    from flows.cli import main

    root = trained  # cvae-latent16-fit v1, the champion
    client = MlflowClient(_uri(root))
    cmd = [sys.executable, "-m", "flows.cli", "run", "train", "--latent", "16", "--recipe", "fit", "--epochs", "3",
           "--data-root", str(root)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    # the registry's own table read directly: a query of ~1 ms where MlflowClient's takes ~40 ms,
    # which, 50 times a second, took a core from the training it waits for
    registry = sqlite3.connect(f"file:{root / '06_models' / 'mlflow.db'}?mode=ro", uri=True)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        try:
            versions = registry.execute("SELECT count(*) FROM model_versions WHERE name = 'cvae-latent16-fit' "
                                        "AND current_stage != 'Deleted_Internal'").fetchone()[0]
        except sqlite3.OperationalError:  # locked by the writer for a moment
            versions = 0
        if versions == 2:
            os.killpg(proc.pid, signal.SIGKILL)  # registered; the promotion decision (an evaluation) is under way
            break
        time.sleep(0.02)
    registry.close()
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert int(client.get_model_version_by_alias("cvae-latent16-fit", "champion").version) == 1
    capsys.readouterr()
    assert main(["registry", "check", "--data-root", str(root)]) == 0
    assert "2 version(s), all whole" in capsys.readouterr().out
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert sorted(int(v.version) for v in client.search_model_versions("name='cvae-latent16-fit'")) == [1, 2]


def test_family_names_carry_the_data_format(trained):
    """Models of the raw format register as their own families (`-raw`): a raw training never
    adds a version to, or moves the champion of, the simplified family."""
    from mlflow import MlflowClient

    root = trained  # cvae-latent16-fit v1 on the simplified dataset
    build_dataset(source=str(root.parent / "source"), format="raw", categories=CATS, per_class=10, data_root=str(root),
                  overrides=SPLIT)
    raw = train(latents=[16], recipes=["fit", "pca"], epochs=1, format="raw", data_root=str(root))
    assert sorted(m["name"] for m in raw["models"]) == ["cvae-latent16-fit-raw", "pca-latent16-raw"]
    client = MlflowClient(_uri(root))
    assert [int(v.version) for v in client.search_model_versions("name='cvae-latent16-fit'")] == [1]
    raw_run = client.get_run(raw["models"][0]["run_id"])
    assert raw_run.data.tags["data_format"] == "raw" and raw_run.data.tags["model_family"] == "cvae-latent16-fit-raw"
    from flows.evaluate import evaluate

    scored = evaluate(latents=[16], recipes=["fit"], format="raw", data_root=str(root))
    assert [m["model"] for m in scored["models"]] == ["cvae-latent16-fit-raw", "cvae-latent16-fit-raw+refined"]


def test_a_diverging_training_stops_in_one_line_and_keeps_the_checkpoint_and_the_champion(trained, tmp_path, capsys,
                                                                                            monkeypatch):
    """A learning rate that blows the weights up: the loss turns non-finite in the first epoch
    that runs; `flow run train` says so in one line (exit 1, no traceback), the last good
    checkpoint stays loadable and the champion stays where it was."""
    import yaml
    from mlflow import MlflowClient

    from flows.cli import main
    from trajectory_lib.core.catalog import default_catalog_path
    from trajectory_lib.model.checkpoint import CHECKPOINT, read_checkpoint_state

    root = trained  # cvae-latent16-fit v1, the champion
    raw = yaml.safe_load(default_catalog_path().read_text())
    fit = raw["train"]["recipes"]["fit"]
    raw["train"]["recipes"]["fit"] = {**fit, "loop": {**fit.get("loop", {}), "learning_rate": 1e12, "grad_clip": 0,
                                                       "warmup_steps": 0}}
    catalog = tmp_path / "diverging.yaml"
    catalog.write_text(yaml.safe_dump(raw))
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(catalog))
    capsys.readouterr()
    assert main(["run", "train", "--latent", "16", "--recipe", "fit", "--epochs", "3", "--data-root", str(root)]) == 1
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if line.startswith("flow: ")]
    assert len(said) == 1 and "the training diverged at epoch" in said[0], err[-2000:]
    assert "Traceback" not in err
    client = MlflowClient(_uri(root))
    assert [int(v.version) for v in client.search_model_versions("name='cvae-latent16-fit'")] == [1]
    assert int(client.get_model_version_by_alias("cvae-latent16-fit", "champion").version) == 1
    ckpts = list(root.glob(f"06_models/*/cvae_fit_latent16_*/{CHECKPOINT}"))
    assert len(ckpts) == 2  # v1's, and the diverged training's last good one (epoch 1: one step per epoch here)
    assert all(read_checkpoint_state(c)["epoch"] == 1 for c in ckpts)


def test_a_build_publishing_while_a_streaming_training_reads_loses_no_file(built, fixtures_dir, tmp_path):
    """`flow run train` streaming from the shards (no preload, no stream copy) while
    `flow run build-dataset` publishes a new version on the same data root: the training ends
    on the version it started with, and both versions verify afterwards."""
    import signal
    import subprocess
    import sys
    import time

    import yaml

    from trajectory_lib.core.catalog import CATALOG_ENV, default_catalog_path
    from trajectory_lib.dataset import versions
    from trajectory_lib.dataset.shards import verify
    from trajectory_lib.model.checkpoint import CHECKPOINT, read_checkpoint_state

    root = built
    raw = yaml.safe_load(default_catalog_path().read_text())
    raw["train"]["loop"].update(preload=False, stream_copy=False, batch_size=8, progress=False)
    raw["run"]["split"] = {"train": 0.6, "val": 0.2, "test": 0.2}
    catalog = tmp_path / "streaming.yaml"
    catalog.write_text(yaml.safe_dump(raw))
    env = {**os.environ, CATALOG_ENV: str(catalog)}
    pointer = _manifest_of(root)
    old = json.loads(pointer.read_text())["dataset_version"]
    trainer = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "train", "--latent", "16", "--recipe", "fit",
                                "--epochs", "6", "--data-root", str(root)], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    deadline, ckpt = time.time() + 180, None
    while ckpt is None and time.time() < deadline and trainer.poll() is None:
        for c in root.glob(f"06_models/{old}/cvae_fit_latent16_*/{CHECKPOINT}"):
            ckpt = c if read_checkpoint_state(c)["epoch"] >= 1 else None
        time.sleep(0.1)
    assert ckpt is not None, "the training never reached its first checkpoint"
    assert versions.is_pinned(pointer.parent, old)  # it holds the version it reads
    # the trainer is paused mid-training (its open shards, its pin) while the build publishes, so
    # the overlap is certain whatever the machine's speed; then it reads its remaining epochs
    os.kill(trainer.pid, signal.SIGSTOP)
    try:
        build = subprocess.run([sys.executable, "-m", "flows.cli", "run", "build-dataset", "--source", str(fixtures_dir),
                                "--categories", ",".join(CATS), "--per-class", "20", "--workers", "0",
                                "--data-root", str(root)],
                               env=env, capture_output=True, text=True, timeout=600)
    finally:
        os.kill(trainer.pid, signal.SIGCONT)
    assert build.returncode == 0, build.stderr[-3000:]
    new = json.loads(pointer.read_text())["dataset_version"]
    assert new != old and read_checkpoint_state(ckpt)["epoch"] < 6, "the training had ended: no overlap tested"
    out = trainer.communicate(timeout=600)[0]
    assert trainer.returncode == 0, out[-3000:]
    assert read_checkpoint_state(ckpt)["epoch"] == 6  # it went on reading the old version's shards
    sidecar = json.loads((ckpt.parent / "model.json").read_text())
    assert sidecar["dataset_version"] == old
    assert verify(versions.version_manifest(pointer.parent, old)) == [] and verify(pointer) == []
    # the old version stays while a model trained on it is registered
    from flows.cli import main

    assert main(["dataset", "gc", "--data-root", str(root)]) == 0
    assert verify(versions.version_manifest(pointer.parent, old)) == []


def test_the_parzen_prior_takes_the_catalogs_bandwidth_scale(trained, tmp_path, monkeypatch):
    """generate.parzen_scale (null: latent_prior.PARZEN_SCALE) sets each task's Parzen width as that
    multiple of its code spacing, and a prior fitted at another scale is another folder, not a
    stale cache hit."""
    from prefect import flow

    from tasks.generate import latent_prior as latent_prior_task
    from tests.shared_roots import small_catalog
    from trajectory_lib.model.latent_prior import PARZEN_SCALE

    @flow(name="parzen-prior")  # as the generate flows call it
    def latent_prior(uri: str, manifest: str, root: str) -> str:
        return latent_prior_task(uri, manifest, root)

    manifest = str(Catalog.load(trained).path("shard_manifest", format="simplified"))
    uri = "models:/cvae-latent16-fit@champion"
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(small_catalog(tmp_path / "null.yaml", generate={"parzen_scale": None})))
    default = Path(latent_prior(uri, manifest, str(trained)))
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(small_catalog(tmp_path / "wider.yaml",
                                                               generate={"parzen_scale": 2 * PARZEN_SCALE})))
    wider = Path(latent_prior(uri, manifest, str(trained)))
    a, b = (json.loads((folder / "latent_prior.json").read_text()) for folder in (default, wider))
    assert wider != default and a["config"]["bandwidth_scale"] == PARZEN_SCALE
    assert b["config"]["bandwidth_scale"] == 2 * PARZEN_SCALE
    assert a["bandwidths"].keys() == b["bandwidths"].keys() == set(CATS)
    assert all(b["bandwidths"][t] == pytest.approx(2 * a["bandwidths"][t], abs=2e-4) for t in CATS)
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(small_catalog(tmp_path / "bad.yaml", generate={"parzen_scale": 0})))
    from trajectory_lib.core.config import ConfigError
    with pytest.raises(ConfigError, match="generate.parzen_scale = 0: must be"):
        latent_prior(uri, manifest, str(trained))
