"""`flow run build-dataset` as a user runs it: a subprocess, on a temporary local Prefect API
(the CLI's own, ``_env``) or, where the server is not what a test is about, on the session's
(``_on_the_session_server``: no server start per run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

FLOW = [sys.executable, "-m", "flows.cli"]


def _env(tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(tmp_path / "prefect_home")
    return env


def _on_the_session_server(tmp_path: Path) -> dict[str, str]:
    """``_env`` with the session's server (the ``prefect_api`` fixture's PREFECT_API_URL)."""
    return {**_env(tmp_path), "PREFECT_API_URL": os.environ["PREFECT_API_URL"]}


def test_cli_raw_format_on_a_folder_of_unseen_categories(fixtures_dir, tmp_path, prefect_api):
    report = tmp_path / "out" / "report.json"
    proc = subprocess.run(
        [*FLOW, "run", "build-dataset", "--source", str(fixtures_dir), "--format", "raw",
         "--categories", "The Eiffel Tower,zigzag", "--per-class", "20",
         "--data-root", str(tmp_path / "data"), "--report", str(report)],
        capture_output=True, text=True, env=_on_the_session_server(tmp_path), timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rep = json.loads(report.read_text())
    assert rep["format"] == "raw" and rep["reconciles"]
    for cat in ("The Eiffel Tower", "zigzag"):
        row = rep["categories"][cat]
        assert row["accepted"] == 20 and row["capped"] == row["lines"] - 20 - row["quarantined"] - row["duplicates"]
    assert (tmp_path / "data" / "03_primary" / "waypoints" / "raw" / "zigzag.npz").exists()
    assert "counts reconcile: True" in proc.stdout and "zigzag" in proc.stdout


def test_cli_missing_category_file_fails_that_category_with_exit_1(fixtures_dir, tmp_path, prefect_api):
    proc = subprocess.run(
        [*FLOW, "run", "build-dataset", "--source", str(fixtures_dir), "--categories", "teddy-bear,zigzag",
         "--workers", "0", "--data-root", str(tmp_path / "data")],
        capture_output=True, text=True, env=_on_the_session_server(tmp_path), timeout=300)
    assert proc.returncode == 1
    rep = json.loads((tmp_path / "data" / "08_reporting" / "build_report_simplified.json").read_text())
    assert rep["categories"]["teddy-bear"]["status"] == "ok"
    assert rep["categories"]["zigzag"]["status"] == "failed"
    assert "zigzag" in rep["categories"]["zigzag"]["error"] and "SourceNotFoundError" in rep["categories"]["zigzag"]["error"]


def test_a_build_refused_for_an_empty_split_says_so_in_one_line_without_a_traceback(tmp_path, prefect_api):
    """Four bundled tasks of 4 drawings each leave a val or test split empty: the dataset is not
    published; the user sees Prefect's run lines and one `flow:` line, no traceback."""
    proc = subprocess.run(
        [*FLOW, "run", "build-dataset", "--categories", "ant,apple,cactus,candle", "--per-class", "4",
         "--workers", "0", "--data-root", str(tmp_path / "data")], capture_output=True, text=True,
        env=_on_the_session_server(tmp_path), timeout=300)
    assert proc.returncode == 1, proc.stderr[-3000:]
    said = [line for line in proc.stderr.splitlines() if line.startswith("flow: ")]
    assert len(said) == 1 and "the dataset was not published" in said[0] and "is empty for task" in said[0], said
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]


def test_cli_rejects_a_name_that_is_not_a_category(tmp_path):
    proc = subprocess.run([*FLOW, "run", "build-dataset", "--categories", "apple,../etc"],
                          capture_output=True, text=True, env=_env(tmp_path), timeout=60)
    assert proc.returncode == 2 and "path separator" in proc.stderr


def test_cli_bad_arguments_get_one_line_and_exit_2_before_anything_starts(tmp_path, capsys):
    """The first case as a user meets it (a process), the others in this one (the same `main`)."""
    from flows.cli import main

    cases = ((["--per-class", "-1"], ("per_class", "-1", ">= 1")),
             (["--workers", "-1"], ("workers", "-1", ">= 0")),
             (["--batch-size", "0"], ("batch_size", "0", ">= 1")),
             (["--vertical-floor", "0.004"], ("vertical_floor", "0.004", "pen_up_clearance")),
             (["--source", str(tmp_path / "nowhere")], ("--source", "no such file or folder")))
    for i, (args, words) in enumerate(cases):
        argv = ["run", "build-dataset", *args, "--data-root", str(tmp_path / "data")]
        if i == 0:
            proc = subprocess.run([*FLOW, *argv], capture_output=True, text=True, env=_env(tmp_path), timeout=60)
            code, err = proc.returncode, proc.stderr
        else:
            code, err = main(argv), capsys.readouterr().err
        assert code == 2, (args, err[-2000:])
        lines = err.strip().splitlines()
        assert len(lines) == 1 and all(w in lines[0] for w in words), (args, lines)
        assert not (tmp_path / "data").exists()  # nothing ran


def test_flow_parameters_from_a_deployment_get_the_same_checks():
    import pytest

    from flows.build_dataset import build_dataset
    from trajectory_lib.core.config import ConfigError

    with pytest.raises(ConfigError, match=r"run\.ingest\.per_class = -1: must be an integer >= 1"):
        build_dataset.fn(per_class=-1)
    with pytest.raises(ConfigError, match=r"run\.execution\.workers = -1: must be an integer >= 0"):
        build_dataset.fn(overrides={"execution": {"workers": -1}})


def test_cli_rerun_of_a_finished_build_exits_0_from_the_cache(fixtures_dir, tmp_path, prefect_api):
    args = [*FLOW, "run", "build-dataset", "--source", str(fixtures_dir), "--categories", "teddy-bear,alarm clock",
            "--workers", "0", "--data-root", str(tmp_path / "data")]
    first = subprocess.run(args, capture_output=True, text=True, env=_on_the_session_server(tmp_path), timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    again = subprocess.run(args, capture_output=True, text=True, env=_on_the_session_server(tmp_path), timeout=300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "cached" in again.stdout and "counts reconcile: True" in again.stdout


def test_empty_lists_and_bad_training_options_are_argument_errors(capsys, tmp_path):
    from flows.cli import main

    for argv, words in ((["run", "build-dataset", "--categories", ""], "--categories: an empty list"),
                        (["run", "train", "--latent", ""], "--latent: an empty list"),
                        (["run", "train", "--latent", "24"], "must be one of [16, 32, 64, 128]"),
                        (["run", "train", "--recipe", "mse"], "recipes ['mse']: each must be one of ['paper', 'task-space', 'fit', 'pca']"),
                        (["run", "pipeline", "--epochs", "0"], "epochs = 0: must be an integer >= 1")):
        assert main([*argv, "--data-root", str(tmp_path / "data")]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (argv, err)
    assert not (tmp_path / "data").exists()


def test_cli_runs_share_one_migrated_server_database_and_record_their_runs(fixtures_dir, tmp_path):
    """The temporary server's database lives in the cache folder, not in PREFECT_HOME: two runs
    started together on a new one both work (one migrates, the other waits), a later run reuses
    the same file (a successful start leaves the marker that lets later ones skip its checks),
    and every flow and task run
    reaches it in a final state before the server stops."""
    import sqlite3
    from importlib.metadata import version

    from trajectory_lib.core import kernel_cache

    # a new cache folder for the server's database; the session's compiled kernels (not a recompile per run)
    env = {**_env(tmp_path), "TRAJECTORY_CACHE_DIR": str(tmp_path / "cache"),
           "NUMBA_CACHE_DIR": str(kernel_cache.cache_folder())}
    db = tmp_path / "cache" / "prefect" / f"server-{version('prefect')}.db"

    def cmd(name: str) -> list[str]:
        return [*FLOW, "run", "build-dataset", "--source", str(fixtures_dir), "--format", "raw",
                "--categories", "zigzag", "--per-class", "20", "--workers", "0", "--data-root", str(tmp_path / name)]

    pair = [subprocess.Popen(cmd(n), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            for n in ("a", "b")]
    for p in pair:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, out[-2000:] + err[-3000:]
    inode = db.stat().st_ino
    third = subprocess.run(cmd("c"), capture_output=True, text=True, env=env, timeout=300)
    assert third.returncode == 0, third.stderr[-3000:]
    assert db.stat().st_ino == inode  # the same file: reused, not made again
    assert not (tmp_path / "prefect_home" / "prefect.db").exists()

    with sqlite3.connect(db) as con:
        runs = con.execute("SELECT r.state_type FROM flow_run r JOIN flow f ON r.flow_id = f.id "
                           "WHERE f.name = 'build-dataset'").fetchall()
        tasks = con.execute("SELECT state_type, count(*) FROM task_run GROUP BY state_type").fetchall()
        revision = con.execute("SELECT version_num FROM alembic_version").fetchone()[0]
    # what lets a later start skip the migration check: the schema a successful start left
    assert json.loads(db.with_name(db.name + ".ready.json").read_text())["revision"] == revision
    assert runs == [("COMPLETED",)] * 3
    states = dict(tasks)
    # per run: ingest (a local source: no download task), 1 plan batch, shards, report, figure
    assert states == {"COMPLETED": 3 * 5}, states


def test_a_bad_catalog_setting_is_one_line_and_exit_2_when_the_catalog_is_loaded(tmp_path, capsys, monkeypatch):
    """A recipe whose kernel cannot undo its stride, or an unknown default recipe, is caught
    before any command works (not when a model is built), with one line and exit 2."""
    import yaml

    from trajectory_lib.core.catalog import default_catalog_path

    raw = yaml.safe_load(default_catalog_path().read_text())
    cases = []
    bad_kernel = json.loads(json.dumps(raw))
    bad_kernel["train"]["recipes"]["fit"] = {**bad_kernel["train"]["recipes"]["fit"],
                                             "model": {**bad_kernel["train"]["recipes"]["fit"].get("model", {}),
                                                       "kernel": 4, "stride": 1}}
    cases.append((bad_kernel, "train recipe 'fit': train.model.kernel = 4 with stride 1"))
    unknown = json.loads(json.dumps(raw))
    unknown["train"]["recipe"] = "fast"
    cases.append((unknown, "train.recipe = 'fast': must be one of"))
    from flows.cli import main

    for i, (catalog, expected) in enumerate(cases):
        path = tmp_path / f"catalog{i}.yaml"
        path.write_text(yaml.safe_dump(catalog))
        monkeypatch.setenv("TRAJECTORY_CATALOG", str(path))
        for j, argv in enumerate((["run", "train", "--latent", "16"], ["run", "evaluate"], ["registry", "check"])):
            argv = [*argv, "--data-root", str(tmp_path / "data")]
            if i == j == 0:  # once as a user meets it (a process), then in this one (the same `main`)
                proc = subprocess.run([*FLOW, *argv], capture_output=True, text=True,
                                      env={**_env(tmp_path), "TRAJECTORY_CATALOG": str(path)}, timeout=120)
                code, err = proc.returncode, proc.stderr
            else:
                code, err = main(argv), capsys.readouterr().err
            lines = err.strip().splitlines()
            assert code == 2 and len(lines) == 1 and expected in lines[0], (argv, err[-2000:])
    assert not (tmp_path / "data").exists()  # nothing started


def test_flow_version_names_the_package_prefect_torch_and_mlflow(tmp_path):
    from importlib.metadata import version

    proc = subprocess.run([*FLOW, "--version"], capture_output=True, text=True, env=_env(tmp_path), timeout=60)
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    assert line.startswith("trajectory_lib 0.") and f"Prefect {version('prefect')}" in line
    assert f"torch {version('torch')}" in line and "MLflow " in line and "not installed" not in line


def test_every_run_subcommand_help_gives_an_example_and_the_defaults_it_will_use(tmp_path, capsys):
    from flows.cli import main

    root = tmp_path / "root"
    for argv, wants in ((["run", "build-dataset"], []), (["run", "train"], ["registry", "latent sizes 16,32,64,128"]),
                        (["run", "retrain"], ["registry"]), (["run", "evaluate"], ["registry"]),
                        (["run", "generate"], ["registry"]), (["run", "pipeline"], ["registry"]),
                        (["export", "ros"], []), (["dataset", "gc"], []), (["registry", "check"], ["registry"])):
        with pytest.raises(SystemExit) as done:
            import unittest.mock

            with unittest.mock.patch.dict(os.environ, {"TRAJECTORY_DATA_ROOT": str(root)}):
                main([*argv, "--help"])
        assert done.value.code == 0
        out = capsys.readouterr().out
        example = out.split("example:\n", 1)[1].splitlines()[0].strip()
        assert example.startswith(f"flow {' '.join(argv)}"), (argv, example)
        assert f"defaults: data root {root}" in out and all(w in out for w in wants), (argv, out[-600:])


def test_the_main_job_builds_with_its_augmentation_and_pen_descent_unless_told_otherwise():
    """flow run pipeline's dataset: 3 copies and the pen's descent in steps to 6 mm (flows/pipeline.py);
    a given --augment or --vertical-floor wins, the CLI's unset options (None) do not."""
    from flows.pipeline import MAIN_JOB_AUGMENT, MAIN_JOB_VERTICAL_FLOOR, main_job_overrides

    unset = main_job_overrides({"ingest": {"augment": None}, "planning": {"vertical_floor": None, "force_ompl": None}})
    assert unset["ingest"] == {"augment": MAIN_JOB_AUGMENT} and MAIN_JOB_AUGMENT == 3
    assert unset["planning"] == {"vertical_floor": MAIN_JOB_VERTICAL_FLOOR} and MAIN_JOB_VERTICAL_FLOOR == 0.006
    given = main_job_overrides({"ingest": {"augment": 0}, "planning": {"vertical_floor": 0.01, "force_ompl": True},
                                "scene": {"pen_up_clearance": 0.005}})
    assert given["ingest"] == {"augment": 0}
    assert given["planning"] == {"vertical_floor": 0.01, "force_ompl": True}
    assert given["scene"] == {"pen_up_clearance": 0.005}
    assert main_job_overrides(None)["planning"] == {"vertical_floor": 0.006}


def test_the_main_job_checks_its_own_pen_descent_against_the_catalog_before_anything_starts(tmp_path, capsys,
                                                                                          monkeypatch):
    """A catalog whose pen-up clearance lies above the main job's 6 mm floor: `flow run pipeline`
    says so in one line with exit 2 before building (not as a traceback from inside the flow)."""
    import yaml

    from flows.cli import main
    from trajectory_lib.core.catalog import default_catalog_path

    raw = yaml.safe_load(default_catalog_path().read_text())
    raw["run"]["scene"]["pen_up_clearance"] = 0.008
    path = tmp_path / "catalog.yaml"
    path.write_text(yaml.safe_dump(raw))
    monkeypatch.setenv("TRAJECTORY_CATALOG", str(path))
    code, err = main(["run", "pipeline", "--data-root", str(tmp_path / "data")]), capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and "run.planning.vertical_floor = 0.006" in lines[0], err[-2000:]
    assert not (tmp_path / "data").exists()
