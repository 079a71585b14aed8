"""Every expected failure of every `flow` subcommand is one line and exit 1, never a traceback:
no dataset (a missing or an empty data root), a dataset and no trained model, a deleted shard, a
registry whose weights are gone. The line names what is missing and the command that makes it."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.flows.conftest import CATS

NO_DATASET = "flow run build-dataset"
NO_MODEL = "flow run train"
TASK = CATS[0]
GENERATE = ["run", "generate", "--task", TASK, "--n", "2", "--latent", "16"]
STUDY = ["run", "generate", "--all-tasks", "--n", "1", "--latent", "16"]


def _one_line_exit_1(argv: list[str], root: Path, capsys, *words: str) -> str:
    from flows.cli import main

    capsys.readouterr()
    status = main([*argv, "--data-root", str(root)])
    out, err = capsys.readouterr()
    said = [line for line in err.splitlines() if line.startswith("flow: ")]
    assert status == 1, (argv, status, err[-2000:])
    assert "Traceback" not in err + out, (argv, err[-3000:])
    assert len(said) == 1 and all(w in said[0] for w in words), (argv, said, err[-2000:])
    return said[0]


@pytest.mark.parametrize("root_kind", ["missing", "empty"])
def test_no_dataset_is_one_line_for_every_subcommand(prefect_api, tmp_path, monkeypatch, capsys, root_kind):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    root = tmp_path / "data"
    if root_kind == "empty":
        root.mkdir()
    for argv in (["run", "train", "--latent", "16"], ["run", "retrain", "--latent", "16"], ["run", "evaluate"],
                 GENERATE, STUDY, ["export", "ros"], ["dataset", "info"], ["dataset", "verify"], ["dataset", "gc"]):
        _one_line_exit_1(argv, root, capsys, NO_DATASET)


def test_a_dataset_without_a_trained_model_is_one_line(built, capsys):
    for argv in (["run", "evaluate"], ["run", "evaluate", "--models", "16", "--recipe", "fit"], GENERATE, STUDY,
                 ["run", "generate", "--task", TASK, "--model-uri", "models:/cvae-latent16-fit/3"]):
        _one_line_exit_1(argv, built, capsys, NO_MODEL)


def test_a_deleted_shard_is_one_line_naming_the_dataset_and_the_rebuild(trained, capsys):
    import json

    from trajectory_lib.core.catalog import Catalog

    pointer = Catalog.load(trained).path("shard_manifest", format="simplified")
    shard = pointer.parent / json.loads(pointer.read_text())["shards"][0]["file"]
    shard.unlink()
    for argv in (["run", "train", "--latent", "16", "--recipe", "fit", "--epochs", "2"], ["run", "evaluate"],
                 GENERATE, STUDY, ["export", "ros"]):
        said = _one_line_exit_1(argv, trained, capsys, NO_DATASET, "fails verification")
        assert shard.name in said, said
    # verify reports every problem (a report, one line per problem), still no traceback
    from flows.cli import main

    assert main(["dataset", "verify", "--data-root", str(trained)]) == 1
    out, err = capsys.readouterr()
    assert f"PROBLEM {shard.name}" in out or shard.name in out, out
    assert "Traceback" not in out + err


def test_a_registry_whose_weights_are_gone_is_one_line(trained, capsys):
    import shutil

    from mlflow import MlflowClient

    from trajectory_lib.model.registry import get_champion

    uri = f"sqlite:///{trained / '06_models' / 'mlflow.db'}"
    run_id = get_champion("cvae-latent16-fit", uri)["run_id"]
    artifacts = Path(MlflowClient(uri).get_run(run_id).info.artifact_uri.removeprefix("file://"))
    shutil.rmtree(artifacts / "model")
    for argv in (["run", "evaluate", "--models", "16", "--recipe", "fit"], GENERATE, STUDY):
        _one_line_exit_1(argv, trained, capsys, "cvae-latent16-fit", "is missing", NO_MODEL)
