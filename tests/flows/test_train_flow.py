"""train / retrain on a real Prefect API and a real MLflow registry (SQLite under the data root)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from flows.build_dataset import build_dataset
from flows.train import NoDataset, retrain, train
from trajectory_lib.core.catalog import Catalog

CATS = ["The Eiffel Tower", "teddy-bear", "alarm clock"]


@pytest.fixture()
def built(prefect_api, fixtures_dir, tmp_path, monkeypatch) -> Path:
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    source = tmp_path / "source"
    shutil.copytree(fixtures_dir, source)
    root = tmp_path / "data"
    build_dataset(source=str(source), categories=CATS, data_root=str(root),
                  overrides={"split": {"train": 0.6, "val": 0.2, "test": 0.2}})
    return root


def _uri(root: Path) -> str:
    return f"sqlite:///{root / '06_models' / 'mlflow.db'}"


def test_train_registers_a_champion_and_retrain_acts_only_on_a_changed_dataset(built, fixtures_dir, tmp_path):
    from mlflow import MlflowClient

    from trajectory_lib.model.registry import get_champion, load_model

    root = built
    first = train(latents=[16], epochs=2, data_root=str(root))
    (m,) = first["models"]
    assert m["name"] == "cvae-latent16" and m["version"] == 1 and m["promote"] and m["reason"] == "no champion yet"
    assert Path(m["loss_curve"]).stat().st_size > 5_000 and m["epochs_run"] == 2
    champion = get_champion("cvae-latent16", _uri(root))
    assert champion["version"] == 1 and champion["tags"]["dataset_version"] == first["dataset_version"]
    manifest = Catalog.load(root).path("shard_manifest", format="simplified")
    model, meta = load_model("models:/cvae-latent16@champion", _uri(root), manifest_path=manifest)
    assert meta["tasks"] == CATS and meta["model_config"]["latent"] == 16

    again = train(latents=[16], epochs=2, data_root=str(root))  # cached: nothing new
    assert again["models"][0]["version"] == 1 and again["models"][0]["reason"] == "already the champion"
    same = retrain(latents=[16], epochs=2, data_root=str(root))
    assert same["trained"] == 0 and same["unchanged"][0]["action"] == "none"
    client = MlflowClient(_uri(root))
    assert len(client.search_model_versions("name='cvae-latent16'")) == 1

    # a new dataset version: the retrain trains a challenger and records the decision
    build_dataset(source=str(fixtures_dir), categories=CATS, per_class=20, data_root=str(root),
                  overrides={"split": {"train": 0.6, "val": 0.2, "test": 0.2}})
    changed = retrain(latents=[16], epochs=2, data_root=str(root))
    assert changed["trained"] == 1 and changed["dataset_version"] != first["dataset_version"]
    (c,) = changed["models"]
    assert c["version"] == 2 and c["champion_version"] == 1 and c["champion_score"] is not None
    assert c["promote"] == (c["challenger_score"] < c["champion_score"])
    tags = client.get_run(c["run_id"]).data.tags
    assert tags["promotion.promote"] == str(c["promote"]) and "validation loss" in tags["promotion.rule"]
    assert get_champion("cvae-latent16", _uri(root))["version"] == (2 if c["promote"] else 1)


def test_train_without_a_dataset_says_so(prefect_api, tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(NoDataset, match="run `flow run build-dataset` first"):
        train(latents=[16], epochs=1, data_root=str(tmp_path / "empty"))
