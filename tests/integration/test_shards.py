"""HDF5 shards: h5py-readable schema, atomic/resumable writing (kill -9), verify, splits, reader."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from trajectory_lib.dataset import shards as sh
from trajectory_lib.dataset import versions
from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set
from trajectory_lib.core.config import RunConfig
from trajectory_lib.pipeline import plan_and_validate
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings
from trajectory_lib.robot.panda import PAPER_LOWER
from trajectory_lib.dataset.trajectory_io import load_batch

TASKS = ["apple", "candle"]
FRACTIONS = {"train": 0.6, "val": 0.2, "test": 0.2}


@pytest.fixture(scope="module")
def batches(sample_dir, tmp_path_factory) -> list[str]:
    """Two real trajectory batches (apple = label 0, candle = label 1; 25 drawings each)."""
    tmp = tmp_path_factory.mktemp("batches")
    cfg = RunConfig()
    out = []
    for label, cat in enumerate(TASKS):
        ingest_file(sample_dir / "simplified" / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.d",
                    quarantine_out=tmp / f"{cat}.q")
        ws = build_waypoint_set(list(read_drawings(tmp / f"{cat}.d"))[:25], label, cfg.canvas, cfg.pen)
        wp = save_waypoint_set(ws, tmp / f"{cat}.npz")
        stats = plan_and_validate(wp, 0, len(ws), cfg, tmp / f"{cat}.traj.npz")
        assert stats["valid"] == len(ws)
        out.append(stats["path"])
    return out


def _kill_while_writing(batches, root: Path, fractions: dict[str, float], after_shards: int) -> None:
    """kill -9 a process writing shards of 2 once it has reported `after_shards` of them."""
    script = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from trajectory_lib.dataset import shards as sh\n"
        "root = Path(sys.argv[1])\n"
        "def slow(k, n):\n"
        "    print(k, flush=True); time.sleep(0.2)\n"
        f"sh.write_shards({batches!r}, root, root / 'manifest.json', tasks={TASKS!r}, config={{'test': 1}},\n"
        f"                split_fractions={fractions!r}, shard_size=2, progress=slow)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(root)], stdout=subprocess.PIPE, text=True)
    for _ in range(after_shards):
        proc.stdout.readline()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


def _shard_file(root: Path, k: int) -> str:
    return json.loads((root / "manifest.json").read_text())["shards"][k]["file"]


def _write(batches, root: Path, shard_size=8, **kw):
    return sh.write_shards(batches, root, root / "manifest.json", tasks=TASKS, config={"test": 1},
                           split_fractions=FRACTIONS, shard_size=shard_size, **kw)


def test_h5py_alone_reads_a_shard_as_documented(batches, tmp_path):
    m = _write(batches, tmp_path)
    assert m["n_trajectories"] == 50 and m["n_shards"] == 7
    with h5py.File(tmp_path / _shard_file(tmp_path, 0), "r") as f:
        assert f["joints"].shape == (8, 512, 7) and f["joints"].dtype == np.float32
        assert f["pen"].dtype == np.uint8 and f["stroke"].dtype == np.int16 and f["tip_xyz"].shape == (8, 512, 3)
        assert f.attrs["n_max"] == 512 and json.loads(f.attrs["tasks"]) == TASKS
        np.testing.assert_allclose(f.attrs["joint_lower"], PAPER_LOWER)
        x = f["joints"][3]
        q = f.attrs["joint_lower"] + x * (f.attrs["joint_upper"] - f.attrs["joint_lower"])
        key = f["key_id"][3].decode()
        assert json.loads(f.attrs["source_checksums"]) and f.attrs["code_version"]
    # the same trajectory as the planner's artifact, through the documented normalisation
    b = load_batch(batches[0])
    i = list(b.key_id).index(key)
    np.testing.assert_allclose(q, b.joints[i], atol=1e-5)
    assert sh.verify(tmp_path / "manifest.json") == []


def test_kill_9_during_sharding_then_rerun_verifies_and_matches(batches, tmp_path):
    ref = _write(batches, tmp_path / "ref", shard_size=2)
    root = tmp_path / "killed"
    _kill_while_writing(batches, root, FRACTIONS, after_shards=5)  # 5 shards done, the 6th in progress
    finished = sorted(root.glob("shard-*.h5"))
    assert 5 <= len(finished) < ref["n_shards"] and not (root / "manifest.json").exists()
    for f in finished:  # every file that looks whole is whole
        with h5py.File(f, "r") as h:
            assert h["joints"].shape[0] == 2
    m = _write(batches, root, shard_size=2)
    assert sh.verify(root / "manifest.json") == []
    assert m["counts"] == ref["counts"] and m["n_trajectories"] == ref["n_trajectories"]
    assert m["dataset_version"] == ref["dataset_version"]
    assert not list(root.glob("*.tmp"))


def test_verify_reports_truncated_and_bit_flipped_shards(batches, tmp_path):
    _write(batches, tmp_path)
    shard = tmp_path / _shard_file(tmp_path, 1)
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x40
    shard.write_bytes(bytes(data))
    other = tmp_path / _shard_file(tmp_path, 2)
    other.write_bytes(other.read_bytes()[:5000])
    problems = sh.verify(tmp_path / "manifest.json")
    assert any(shard.name in p and "sha256" in p for p in problems)
    assert any(other.name in p and ("unreadable" in p or "sha256" in p) for p in problems)
    from flows.cli import main

    assert main(["dataset", "verify", "--data-root", str(tmp_path / "nowhere")]) == 1


def test_adding_drawings_keeps_every_old_split(batches, tmp_path):
    small = _write(batches[:1], tmp_path / "small", require_complete=False)  # one task of two
    big = _write(batches, tmp_path / "big")

    def splits(root):
        out = {}
        for p in sorted(root.glob("shard-*.h5")):
            with h5py.File(p, "r") as f:
                out.update(zip((k.decode() for k in f["key_id"][:]), f["split"][:].tolist()))
        return out

    old, new = splits(tmp_path / "small"), splits(tmp_path / "big")
    assert len(new) == small["n_trajectories"] + 25 and all(new[k] == s for k, s in old.items())
    assert set(sh.split_of(["6420579601088512"], FRACTIONS).tolist()) <= {0, 1, 2}
    keys = [str(i) for i in range(20000)]
    frac = np.bincount(sh.split_of(keys, FRACTIONS), minlength=3) / len(keys)
    np.testing.assert_allclose(frac, [0.6, 0.2, 0.2], atol=0.02)
    assert big["counts"]["train"]["apple"] == small["counts"]["train"]["apple"]


def test_reader_with_two_workers_yields_each_sample_of_a_split_once(batches, tmp_path):
    m = _write(batches, tmp_path, shard_size=4)
    for split in ("train", "val", "test"):
        ds = sh.ShardDataset(tmp_path / "manifest.json", split=split, max_open_files=2)
        expected = sum(m["counts"][split].values())
        assert len(ds) == expected
        loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2, shuffle=True)
        seen = []
        for batch in loader:
            assert batch["x"].shape[1:] == (512, 7) and batch["x"].dtype == torch.float32
            assert 0 <= batch["x"].min() and batch["x"].max() <= 1
            seen += list(batch["key_id"])
        assert len(seen) == expected == len(set(seen))
    candle = sh.ShardDataset(tmp_path / "manifest.json", split=None, labels=[1])
    assert len(candle) == 25 and (candle.labels() == 1).all()
    q = sh.to_radians(candle[0]["x"].numpy())
    np.testing.assert_allclose(sh.to_normalised(q), candle[0]["x"].numpy(), atol=1e-6)


def test_changed_trajectories_or_split_fractions_rewrite_the_shards(batches, tmp_path):
    m1 = _write(batches, tmp_path / "s")
    # same key_ids, other joint values: the shards must not be kept
    b = load_batch(batches[1])
    b.joints = b.joints + 0.01
    from trajectory_lib.dataset.trajectory_io import save_batch

    changed = save_batch(b, tmp_path / "candle" / "batch-0000.npz")
    m2 = _write([batches[0], str(changed)], tmp_path / "s")
    assert m2["dataset_version"] != m1["dataset_version"] and sh.verify(tmp_path / "s" / "manifest.json") == []
    m3 = sh.write_shards([batches[0], str(changed)], tmp_path / "s", tmp_path / "s" / "manifest.json", tasks=TASKS,
                         config={"test": 1}, split_fractions={"train": 0.5, "val": 0.25, "test": 0.25}, shard_size=8)
    assert m3["dataset_version"] != m2["dataset_version"] and sh.verify(tmp_path / "s" / "manifest.json") == []
    with h5py.File(tmp_path / "s" / _shard_file(tmp_path / "s", 0), "r") as f:
        assert sorted(json.loads(f.attrs["source_checksums"])) == sorted(
            "/".join(Path(p).parts[-2:]) for p in [batches[0], str(changed)])


def test_a_rewrite_killed_half_way_leaves_the_previous_dataset_whole(batches, tmp_path):
    root = tmp_path / "d"
    old = _write(batches, root, shard_size=2)
    old_manifest = (root / "manifest.json").read_text()
    ds = sh.ShardDataset(root / "manifest.json", split=None)
    before = [ds[i]["key_id"] for i in range(len(ds))]
    ds.close()
    # the same data with other split fractions: every shard changes; kill the rewrite half-way
    _kill_while_writing(batches, root, {"train": 0.5, "val": 0.25, "test": 0.25}, after_shards=3)
    assert (root / "manifest.json").read_text() == old_manifest
    assert sh.verify(root / "manifest.json") == []  # the old version, whole
    assert len(sh.stray_files(root / "manifest.json")) >= 3  # the new version's first shards
    ds = sh.ShardDataset(root / "manifest.json", split=None)
    assert [ds[i]["key_id"] for i in range(len(ds))] == before
    ds.close()
    new = sh.write_shards(batches, root, root / "manifest.json", tasks=TASKS, config={"test": 1},
                          split_fractions={"train": 0.5, "val": 0.25, "test": 0.25}, shard_size=2)
    assert new["dataset_version"] != old["dataset_version"]
    assert sh.verify(root / "manifest.json") == [] and sh.stray_files(root / "manifest.json") == []
    # the previous version is immutable: still published and whole beside the new one
    old_path = versions.version_manifest(root, old["dataset_version"])
    assert sh.verify(old_path) == [] and json.loads(old_path.read_text()) == json.loads(old_manifest)
    names = {e["file"] for e in new["shards"]} | {e["file"] for e in old["shards"]}
    assert sorted(p.name for p in root.glob("shard-*.h5")) == sorted(names)
    # gc removes the old version while nobody pins it, and only its files
    report = versions.collect_garbage(root)
    assert report.removed == [old["dataset_version"]] and report.kept == {new["dataset_version"]: "current"}
    assert sorted(p.name for p in root.glob("shard-*.h5")) == sorted(e["file"] for e in new["shards"])
    assert sh.verify(root / "manifest.json") == [] and not old_path.exists()


def test_a_pinned_version_survives_gc_and_a_gone_one_is_a_clear_error(batches, tmp_path):
    import subprocess
    import sys

    root = tmp_path / "d"
    old = _write(batches, root, shard_size=4)
    new = sh.write_shards(batches, root, root / "manifest.json", tasks=TASKS, config={"test": 2},
                          split_fractions=FRACTIONS, shard_size=4)
    assert [v.current for v in versions.list_versions(root)] == [False, True]
    old_path = versions.version_manifest(root, old["dataset_version"])
    # a reader in another process pins the old version (a kill -9 would drop its pin with it)
    code = ("import sys, time; from trajectory_lib.dataset.versions import pinned\n"
            f"with pinned({str(old_path)!r}):\n    print('pinned', flush=True); sys.stdin.read()")
    reader = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert reader.stdout.readline().strip() == "pinned"
    assert versions.is_pinned(root, old["dataset_version"])
    report = versions.collect_garbage(root)
    assert report.removed == [] and report.kept[old["dataset_version"]] == "a reader holds it"
    assert sh.verify(old_path) == []
    reader.communicate("", timeout=30)  # the reader ends: its pin goes with it
    assert versions.collect_garbage(root, keep=[old["dataset_version"]]).removed == []  # a model's version stays
    assert versions.collect_garbage(root, dry_run=True).removed == [old["dataset_version"]] and old_path.exists()
    assert versions.collect_garbage(root).removed == [old["dataset_version"]]
    with pytest.raises(versions.DatasetVersionGone, match="removed"):
        with versions.pinned(old_path):
            pass
    with versions.pinned(root / "manifest.json") as current:  # the pointer pins the current version
        assert current == versions.version_manifest(root, new["dataset_version"])
        assert versions.is_pinned(root, new["dataset_version"])
