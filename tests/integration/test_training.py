"""CVAE training on a tiny real dataset: batches from the shards, loss falls, kill + resume is
bit-equal, best weights in safetensors, MLflow run + registry + champion alias (SQLite)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from trajectory_lib.model import registry
from trajectory_lib.model.checkpoint import load_weights
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig
from trajectory_lib.model.data import ShardBatches, prune_stream_copies
from trajectory_lib.model.training import train

TINY = ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5)
LOOP = TrainConfig(epochs=4, batch_size=8, block_rows=4, patience=8, seed=3, threads=2, device="cpu", progress=False)


@pytest.fixture(scope="module")
def dataset(tiny_dataset) -> tuple[Path, list[str]]:
    return tiny_dataset


def _rows_of(manifest: Path, split: int) -> dict[bytes, int]:
    """key_id -> label of a split, read with h5py alone."""
    out = {}
    for e in json.loads(manifest.read_text())["shards"]:
        with h5py.File(manifest.parent / e["file"], "r") as f:
            for k, s, lab in zip(f["key_id"][:], f["split"][:], f["label"][:]):
                if s == split:
                    out[k] = int(lab)
    return out


def test_batches_cover_the_split_once_in_a_seeded_order(dataset):
    manifest, tasks = dataset
    src = ShardBatches(manifest, "train", 8, block_rows=3, tasks=tasks)
    expected = _rows_of(manifest, 0)
    assert src.n_samples == len(expected) and sorted(src.labels()) == sorted(expected.values())
    first = [(x.clone(), y.clone()) for x, y in src.epoch(seed=1, epoch=1)]
    xs = torch.cat([x for x, _ in first])
    assert xs.shape == (len(expected), 512, 7) and len(first) == len(src)
    assert len({x.numpy().tobytes() for x in xs}) == len(expected)  # every sample exactly once
    again = list(src.epoch(seed=1, epoch=1))
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) for a, b in zip(first, again))
    other = torch.cat([x for x, _ in src.epoch(seed=1, epoch=2)])
    assert not torch.equal(xs, other)
    pre = ShardBatches(manifest, "train", 8, block_rows=3, preload=True)  # same batches from memory
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) for a, b in zip(first, pre.epoch(1, 1)))
    val = ShardBatches(manifest, "val", 8)
    assert val.n_samples == len(_rows_of(manifest, 1))
    with pytest.raises(ValueError, match="expected"):
        ShardBatches(manifest, "train", tasks=list(reversed(tasks)))


def test_stream_copy_gives_the_shards_batches_and_is_rewritten_when_damaged(dataset, tmp_path):
    manifest, tasks = dataset
    shards = ShardBatches(manifest, "train", 8, block_rows=3)
    copied = ShardBatches(manifest, "train", 8, block_rows=3, stream_copy=tmp_path / "v1")
    assert (shards.source, copied.source) == ("shards", "stream copy")
    path = tmp_path / "v1" / "train.npy"
    assert np.load(path, mmap_mode="r").shape == (shards.n_samples, 512, 7)
    assert all(torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
               for a, b in zip(shards.epoch(1, 1), copied.epoch(1, 1)))
    path.write_bytes(path.read_bytes()[:1000])  # a truncated copy is not a whole split: rewritten
    again = ShardBatches(manifest, "train", 8, block_rows=3, stream_copy=tmp_path / "v1")
    assert all(torch.equal(a[0], b[0]) for a, b in zip(shards.epoch(2, 2), again.epoch(2, 2)))
    assert sorted(p.name for p in path.parent.iterdir()) == ["train.npy"]  # no temporary left
    blocked = tmp_path / "file"  # a copy that cannot be written: the shards serve, with a warning
    blocked.write_text("")
    with pytest.warns(UserWarning, match="streaming from the shards"):
        fallback = ShardBatches(manifest, "train", 8, block_rows=3, stream_copy=blocked / "v1")
    assert fallback.source == "shards"
    assert all(torch.equal(a[0], b[0]) for a, b in zip(shards.epoch(3, 3), fallback.epoch(3, 3)))
    (tmp_path / "v0").mkdir()
    assert prune_stream_copies(tmp_path / "v1") == [tmp_path / "v0"] and not (tmp_path / "v0").exists()
    assert path.exists()
    # a streamed training reads the copy and learns exactly what a preloaded one learns
    loop = replace(LOOP, epochs=1)
    streamed = train(TINY, LossConfig(), replace(loop, preload=False), manifest, tmp_path / "s", resume=False,
                     stream_copy_dir=tmp_path / "c")
    in_memory = train(TINY, LossConfig(), replace(loop, preload=True), manifest, tmp_path / "m", resume=False)
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == ["train.npy", "val.npy"]
    a, b = load_file(streamed.weights), load_file(in_memory.weights)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("loop", [{}, {"optimizer": "adamw", "precision": "bfloat16", "fused_optimizer": True}],
                         ids=["float32", "bfloat16-fused-adamw"])
def test_loss_falls_and_best_weights_are_safetensors(dataset, tmp_path, loop):
    manifest, tasks = dataset
    seen = []
    result = train(TINY, LossConfig(), replace(LOOP, epochs=6, **loop), manifest, tmp_path, callbacks=[seen.append],
                   tasks=tasks)
    totals = [m.train["total"] for m in result.history]
    assert [m.epoch for m in seen] == [1, 2, 3, 4, 5, 6]
    assert totals[-1] < 0.8 * totals[0], totals
    assert all(m.samples_per_s > 0 and np.isfinite(m.val["task_space"]) for m in seen)
    model, meta = load_weights(result.weights)  # safetensors + JSON sidecar
    assert meta["tasks"] == tasks and meta["epoch"] == result.best_epoch
    assert meta["dataset_version"] == json.loads(manifest.read_text())["dataset_version"]
    assert meta["val_loss"] == min(m.val["total"] for m in result.history)
    for k, v in result.model.state_dict().items():  # the returned model holds the best weights
        assert torch.equal(v, model.state_dict()[k])


class _Kill(RuntimeError):
    pass


def _kill_after(epoch: int):
    def callback(m):
        if m.epoch == epoch:
            raise _Kill(f"killed after epoch {epoch}")
    return callback


def test_killed_and_resumed_training_is_bit_equal(dataset, tmp_path):
    manifest, _ = dataset
    loss = LossConfig(kind="task-space")
    ref = train(TINY, loss, LOOP, manifest, tmp_path / "ref")
    with pytest.raises(_Kill):
        train(TINY, loss, LOOP, manifest, tmp_path / "killed", callbacks=[_kill_after(2)])
    resumed = train(TINY, loss, LOOP, manifest, tmp_path / "killed")
    # a run that hit its epoch limit and is continued with a larger one
    short = train(TINY, loss, replace(LOOP, epochs=1), manifest, tmp_path / "short")
    assert short.epochs_run == 1
    longer = train(TINY, loss, LOOP, manifest, tmp_path / "short")
    for other in (resumed, longer):
        assert other.epochs_run == ref.epochs_run == 4
        assert [m.train for m in other.history] == [m.train for m in ref.history]
        assert [m.val for m in other.history] == [m.val for m in ref.history]
        for name in ("model.safetensors", "checkpoint.safetensors"):
            a, b = load_file(ref.out_dir / name), load_file(other.out_dir / name)
            assert a.keys() == b.keys()
            for k in a:
                if not k.startswith("rng."):
                    assert torch.equal(a[k], b[k]), (name, k)
    with pytest.raises(ValueError, match="another configuration"):
        train(replace(TINY, latent=32), loss, LOOP, manifest, tmp_path / "ref")


def test_registry_log_register_champion_load(dataset, tmp_path):
    manifest, tasks = dataset
    result = train(TINY, LossConfig(), replace(LOOP, epochs=2), manifest, tmp_path / "run")
    uri = f"sqlite:///{tmp_path / '06_models' / 'mlflow.db'}"
    run_id = registry.log_training(result, uri, artifact_root=tmp_path / "06_models" / "artifacts")
    name = registry.model_name(TINY.latent, "paper")
    assert name == "cvae-latent16" and registry.model_name(64, "task-space") == "cvae-latent64-task-space"
    assert registry.register(run_id, name, uri) == 1
    champ = registry.get_champion(name, uri)
    assert champ["version"] == 1 and champ["run_id"] == run_id
    model, meta = registry.load_model(f"models:/{name}@champion", uri, manifest_path=manifest)
    assert meta["run_id"] == run_id and meta["tasks"] == tasks
    for k, v in result.model.state_dict().items():
        assert torch.equal(v, model.state_dict()[k])
    for ref in (f"models:/{name}/1", f"runs:/{run_id}"):
        assert registry.load_model(ref, uri)[1]["run_id"] == run_id
    with pytest.raises(ValueError, match="trained on tasks"):
        registry.load_model(f"models:/{name}@champion", uri, tasks=list(reversed(tasks)))
    # promotion moves the alias; the artifacts live under the data root, not the working directory
    assert registry.register(run_id, name, uri) == 2 and registry.get_champion(name, uri)["version"] == 2
    assert list((tmp_path / "06_models" / "artifacts").rglob("model.safetensors"))
    from mlflow.tracking import MlflowClient

    run = MlflowClient(uri).get_run(run_id)
    assert run.data.tags["dataset_version"] == result.dataset_version
    assert run.data.tags["early_stopping_epoch"] == str(result.best_epoch)
    assert run.data.params["latent"] == "16" and run.data.params["loss"] == "paper"
    assert "val_total" in run.data.metrics
    history = MlflowClient(uri).get_metric_history(run_id, "train_total")
    assert [m.step for m in history] == [1, 2]


def test_tracking_uri_prefers_the_environment(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    db = tmp_path / "06_models" / "mlflow.db"
    assert registry.tracking_uri(db) == f"sqlite:///{db}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert registry.tracking_uri(db) == "http://127.0.0.1:5000"


class _Planted:
    """Unpickling this writes a marker file: proof that a loader unpickled what it was given."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (Path(self.marker), "unpickled"))


@pytest.mark.parametrize("how", ["pickle", "torch.save"])
def test_a_pickled_checkpoint_or_weights_file_planted_in_the_folder_is_refused(tiny_dataset, tmp_path, how):
    import pickle

    import torch

    from trajectory_lib.core.fileio import sha256_file
    from trajectory_lib.model.checkpoint import CHECKPOINT, NotSafetensors, load_weights

    manifest, _ = tiny_dataset
    out = tmp_path / "run"
    cfg = (ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5), LossConfig(),
           TrainConfig(epochs=1, batch_size=8, block_rows=4, threads=1, device="cpu", progress=False))
    result = train(*cfg, manifest, out)
    marker = tmp_path / "marker.txt"
    for target in (out / CHECKPOINT, result.weights):
        if how == "pickle":
            target.write_bytes(pickle.dumps({"model": _Planted(str(marker))}))
        else:
            torch.save({"model": _Planted(str(marker))}, target)
    side = json.loads(result.sidecar.read_text())  # a sidecar that matches the planted file's sha256
    result.sidecar.write_text(json.dumps({**side, "weights_sha256": sha256_file(result.weights)}))
    with pytest.raises(NotSafetensors, match="refused"):
        train(*cfg, manifest, out)  # the resume reads the checkpoint first
    with pytest.raises(NotSafetensors, match="never unpickled"):
        load_weights(result.weights)
    assert not marker.exists()  # nothing was unpickled


@pytest.mark.parametrize("fails", ["fsync", "replace"])
def test_a_write_failure_during_a_checkpoint_save_leaves_the_previous_checkpoint_loadable(tiny_dataset, tmp_path,
                                                                                         monkeypatch, fails):
    """A disk-full during the next epoch's checkpoint (its data write, or its rename) stops the
    training with the error; the previous checkpoint still loads, and a rerun resumes from it."""
    import os

    import trajectory_lib.core.fileio as ck  # where checkpoints are written atomically
    from trajectory_lib.model.checkpoint import CHECKPOINT, read_checkpoint_state

    manifest, _ = tiny_dataset
    out = tmp_path / "run"
    cfg = (ModelConfig(latent=16, channels=(8, 16, 32, 64), kernel=5), LossConfig(),
           TrainConfig(epochs=1, batch_size=8, block_rows=4, threads=1, device="cpu", progress=False))
    train(*cfg, manifest, out)
    before = (out / CHECKPOINT).read_bytes()
    two = (cfg[0], cfg[1], replace(cfg[2], epochs=2))
    real = getattr(os, fails)

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ck.os, fails, broken)
    with pytest.raises(OSError, match="No space left"):
        train(*two, manifest, out)
    monkeypatch.setattr(ck.os, fails, real)
    assert (out / CHECKPOINT).read_bytes() == before and read_checkpoint_state(out / CHECKPOINT)["epoch"] == 1
    assert not list(out.glob("*.tmp"))  # no half-written file left behind
    resumed = train(*two, manifest, out)
    assert resumed.epochs_run == 2


def test_a_pen_head_leaves_the_joints_training_bit_equal_with_clipping_on(dataset, tmp_path):
    """The real loop (AdamW, the tip term, gradient clipping that always engages): the weights of
    everything but the head end the same with and without it, the head learns, and the val loss
    that chooses the epoch leaves the head's term out."""
    manifest, _ = dataset
    loop = replace(LOOP, epochs=2, optimizer="adamw", learning_rate=2e-3, grad_clip=1e-3)
    runs = {}
    for head in (False, True):
        loss = LossConfig(kind="task-space", tip_weight=1000.0, pen_state_weight=1.0 if head else 0.0)
        runs[head] = train(replace(TINY, normalization="dataset", pen_head=head), loss, loop, manifest, tmp_path / str(head))
    plain, with_head = runs[False].model.state_dict(), runs[True].model.state_dict()
    assert plain.keys() == {k for k in with_head if not k.startswith("pen_decoder.")}
    for k, v in plain.items():
        assert torch.equal(v, with_head[k]), k
    assert runs[True].best_epoch == runs[False].best_epoch
    assert all(np.isfinite(m.val["pen_state"]) for m in runs[True].history)
    first, last = (runs[True].history[i].train["pen_state"] for i in (0, -1))
    assert last < first
    with pytest.raises(ValueError, match="pen_state_weight"):
        train(replace(TINY, pen_head=True), LossConfig(), loop, manifest, tmp_path / "untrained-head")
