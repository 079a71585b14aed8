"""The published dataset survives what used to damage it: a capped build has every split, a
failed category leaves the last good dataset as it was, a damaged shard is rewritten."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from flows.build_dataset import BuildFailed, build_dataset
from trajectory_lib.core.catalog import Catalog
from trajectory_lib.dataset.shards import verify

CATS = ["apple", "candle", "face", "cactus"]


@pytest.fixture()
def source(sample_dir, tmp_path) -> Path:
    """A private copy of the embedded sample (simplified) for the test to damage."""
    dst = tmp_path / "source"
    (dst / "simplified").mkdir(parents=True)
    for c in CATS:
        shutil.copyfile(sample_dir / "simplified" / f"{c}.ndjson", dst / "simplified" / f"{c}.ndjson")
    return dst


def _manifest(root: Path) -> Path:
    return Catalog.load(root).path("shard_manifest", format="simplified")


def _samples(manifest: Path) -> dict[str, np.ndarray]:
    out = {}
    for e in json.loads(manifest.read_text())["shards"]:
        with h5py.File(manifest.parent / e["file"], "r") as f:
            for k, j in zip(f["key_id"][:], f["joints"][:]):
                out[k.decode() if isinstance(k, bytes) else str(k)] = j
    return out


def _within_binomial(k: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1


def test_a_capped_build_has_every_split_in_its_fractions(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    cap = 120  # of 320 per category: the survivors are the smallest cap hashes
    result = build_dataset(source=str(source), categories=CATS, per_class=cap, data_root=str(root))
    m = json.loads(Path(result["dataset"]["manifest"]).read_text())
    fractions = m["split_fractions"]
    totals = {s: sum(m["counts"][s].values()) for s in ("train", "val", "test")}
    n_all = sum(totals.values())
    assert n_all >= 0.95 * cap * len(CATS)
    for s, p in fractions.items():
        assert _within_binomial(totals[s], n_all, p), (s, totals)
        for t in CATS:
            n_t = sum(m["counts"][x][t] for x in fractions)
            assert m["counts"][s][t] > 0 and _within_binomial(m["counts"][s][t], n_t, p), (s, t, m["counts"])
    assert verify(_manifest(root)) == []


def test_a_dataset_with_an_empty_split_is_not_published_and_verify_names_it(prefect_api, source, tmp_path):
    from trajectory_lib.dataset.shards import write_shards

    root = tmp_path / "data"
    good = build_dataset(source=str(source), categories=CATS[:2], per_class=60, data_root=str(root))
    published = _manifest(root).read_bytes()
    skewed = {"train": 0.98, "val": 0.01, "test": 0.01}
    with pytest.raises(BuildFailed, match="the dataset was not published: IncompleteDataset"):
        build_dataset(source=str(source), categories=CATS[:2], per_class=30, data_root=str(root),
                      overrides={"split": skewed})
    assert _manifest(root).read_bytes() == published and verify(_manifest(root)) == []
    report = json.loads(Path(good["report"]).read_text())
    assert not report["dataset"]["published"] and "is empty for task" in report["dataset"]["error"]
    # written anyway (require_complete=False), verify names the empty split
    batches = sorted(str(p) for p in (root / "04_feature").rglob("batch-*.npz"))
    other = tmp_path / "forced"
    write_shards(batches, other, other / "manifest.json", tasks=CATS[:2], config={}, split_fractions=skewed,
                 require_complete=False)
    problems = verify(other / "manifest.json")
    assert any(p.startswith("split: val is empty for task") or p.startswith("split: test is empty for task")
               for p in problems), problems


def test_a_failed_category_leaves_the_published_dataset_as_it_was(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    first = build_dataset(source=str(source), categories=CATS, per_class=40, data_root=str(root))
    manifest = _manifest(root)
    published = manifest.read_bytes()
    samples = _samples(manifest)
    (source / "simplified" / "face.ndjson").unlink()
    with pytest.raises(BuildFailed, match="face"):
        build_dataset(source=str(source), categories=CATS, per_class=40, data_root=str(root))
    assert manifest.read_bytes() == published and verify(manifest) == []
    after = _samples(manifest)
    assert after.keys() == samples.keys() and all(np.array_equal(after[k], samples[k]) for k in samples)
    report = json.loads(Path(first["report"]).read_text())
    assert report["categories"]["face"]["status"] == "failed"
    assert report["dataset"]["published"] is False and report["dataset"]["previous_version"] == \
        first["dataset"]["dataset_version"]
    # every category failing publishes nothing either
    for c in CATS:
        (source / "simplified" / f"{c}.ndjson").unlink(missing_ok=True)
    with pytest.raises(BuildFailed):
        build_dataset(source=str(source), categories=CATS, per_class=40, data_root=str(root))
    assert manifest.read_bytes() == published
    # a smaller task list asked for is a new dataset
    shutil.copyfile(Path(__file__).parents[2] / "trajectory_lib" / "sample_data" / "quickdraw" / "simplified" /
                    "apple.ndjson", source / "simplified" / "apple.ndjson")
    build_dataset(source=str(source), categories=["apple"], per_class=40, data_root=str(root))
    assert json.loads(manifest.read_text())["tasks"] == ["apple"] and verify(manifest) == []


def test_a_rerun_rewrites_a_damaged_shard_and_equal_inputs_give_an_equal_version(prefect_api, source, tmp_path):
    root = tmp_path / "data"
    first = build_dataset(source=str(source), categories=CATS[:2], per_class=40, data_root=str(root))
    manifest = _manifest(root)
    samples = _samples(manifest)
    entry = json.loads(manifest.read_text())["shards"][0]
    shard = manifest.parent / entry["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert verify(manifest)  # the damage is seen
    build_dataset(source=str(source), categories=CATS[:2], per_class=40, data_root=str(root))
    assert verify(manifest) == []
    after = _samples(manifest)
    assert after.keys() == samples.keys() and all(np.array_equal(after[k], samples[k]) for k in samples)
    # the same inputs in another data root: the same bytes of every batch, the same dataset version
    other = build_dataset(source=str(source), categories=CATS[:2], per_class=40, data_root=str(tmp_path / "other"))
    assert other["dataset"]["dataset_version"] == first["dataset"]["dataset_version"]
    for a, b in zip(sorted(p for ps in first["trajectories"].values() for p in ps),
                    sorted(p for ps in other["trajectories"].values() for p in ps)):
        assert Path(a).read_bytes() == Path(b).read_bytes()
