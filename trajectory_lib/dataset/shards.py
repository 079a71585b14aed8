"""HDF5 training shards: writer, manifest, stable splits, verification, streaming reader.

This module owns the on-disk format (SPEC 5). One shard, N trajectories, read with h5py alone::

    shard-00000-<content_id[:12]>.h5
    ├── joints       (N, 512, 7) float32  joint angles normalised to [0, 1]:
    │                                     x = (q - joint_lower) / (joint_upper - joint_lower)
    ├── pen          (N, 512)    uint8    1 = pen down
    ├── stroke       (N, 512)    int16    stroke index on pen-down steps, -1 on pen-up steps
    ├── tip_xyz      (N, 512, 3) float32  pen-tip position, world frame, metres (the validator's: numpy FK
    │                                     checked against pybullet to 1 um, or pybullet FK if exhaustive)
    ├── label        (N,)        int16    index into attrs["tasks"]
    ├── split        (N,)        uint8    0 train, 1 val, 2 test (see split_of)
    ├── key_id       (N,)        str      (variable-length UTF-8)
    ├── word         (N,)        str
    ├── countrycode  (N,)        str      '' when unknown
    └── attrs
        ├── format            "trajectory_lib.shard/1"
        ├── joint_lower, joint_upper  (7,) float64, rad (the paper's limits)
        ├── n_max             512
        ├── tasks             JSON list: label -> category
        ├── config            JSON: canvas, pen, scene, planning, validation, robot
        ├── code_version      str
        ├── source_checksums  JSON {trajectory batch file name: sha256}
        ├── split_fractions   JSON {"train", "val", "test"}
        ├── shard_index       int
        └── content_id        sha256 of the key_ids in order, the sha256 of their source batches, the
                              configuration, tasks, splits, storage and code version (resume check)

Per-sample datasets are chunked one trajectory per chunk, compressed with LZF after the shuffle
filter. Chosen by measurement (benchmarks/shard_benchmark.py, 4096 real trajectories, random
access through ShardDataset, medians of 3 on the 2-core machine):

    option                  bytes/trajectory   read tr/s (1 process)   read tr/s (2 workers)
    none, chunk 1                22400               2297                    3375
    lzf+shuffle, chunk 1         15609               1985                    3040
    gzip1+shuffle, chunk 1       14120               1618                    2325
    gzip4+shuffle, chunk 1       13931               1589                    2236
    gzip4+shuffle, chunk 16      12990                429                     737

LZF keeps 90% of the uncompressed read rate at 70% of the size; gzip saves 11% more bytes
but reads 26% slower, and chunks of several trajectories make random access 4x slower.
LZF is built into h5py, so any h5py reads the shards. The manifest
(``shard_manifest`` in the catalog, JSON) lists the shards with their sha256 and counts per
class and split, and a dataset version: sha256 of the shards' content ids (key_ids, the checksums
of their source batches, configuration, storage), so equal content gives an equal version.

Writing is atomic and resumable: a shard's file name holds its ``content_id``
(``shard-<index>-<content_id[:12]>.h5``); it is written to ``<name>.tmp`` and renamed when
complete. A rerun keeps every shard whose content matches and whose bytes still hash to a
published manifest's sha256 (a damaged file is rewritten), writes the others under new names,
then publishes (versions.py: the version's own manifest, then the current pointer, each
atomically). A published version is never modified: its files stay until ``flow dataset gc``
removes the version, so a reader that follows a manifest always finds its shards whole, also
while a newer version is published and when a rewrite was killed half-way (its new files are
then strays; ``stray_files`` lists them and gc removes them).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajectory_lib import __version__
from trajectory_lib.core.fileio import sha256_file
from trajectory_lib.core.hashing import SPLIT_DOMAIN, key_unit
from trajectory_lib.dataset import versions
from trajectory_lib.robot.panda import PAPER_LOWER, PAPER_UPPER, normalise_joints
from trajectory_lib.sketches.canvas import source_key

SHARD_FORMAT = "trajectory_lib.shard/1"
SPLITS = ("train", "val", "test")
N_MAX = 512
PER_SAMPLE = ("joints", "pen", "stroke", "tip_xyz")
DEFAULT_COMPRESSION: dict[str, Any] = {"compression": "lzf", "shuffle": True}


def split_of(key_ids: Sequence[str] | np.ndarray, fractions: dict[str, float]) -> np.ndarray:
    """0/1/2 (train/val/test) from the key_id's split hash (core/hashing.py): a key_id keeps its
    split when data is added, the simplified and raw versions of one drawing share it, and it
    is independent of the per-class cap's order (a capped build has every split). An augmented
    copy (``<key_id>~a<j>``, sketches/canvas.py) takes its source drawing's split, so no drawing
    is seen in training and scored in test."""
    u = np.array([key_unit(SPLIT_DOMAIN, source_key(str(k))) for k in key_ids], float)
    edges = np.cumsum([fractions["train"], fractions["val"]])
    return np.searchsorted(edges, u, side="right").clip(0, 2).astype(np.uint8)


@dataclass(frozen=True)
class _Row:
    label: int
    key_id: str
    batch: int  # index into the batch file list
    row: int


def _index(batch_paths: Sequence[str]) -> list[_Row]:
    rows = []
    for b, path in enumerate(batch_paths):
        with np.load(path, allow_pickle=False) as z:
            for r, (label, key) in enumerate(zip(z["label"].tolist(), z["key_id"].tolist())):
                rows.append(_Row(int(label), str(key), b, r))
    # by class, then in batch order: a shard reads each source batch file once
    rows.sort(key=lambda x: (x.label, x.batch, x.row))
    return rows


class IncompleteDataset(ValueError):
    """The new dataset would lack a task or a split: it is not published (the old one stays)."""


def completeness_problems(counts: dict[str, dict[str, int]], tasks: Sequence[str],
                          fractions: dict[str, float]) -> list[str]:
    """A task without trajectories, or a split of non-zero fraction empty for a task."""
    out = []
    for t in tasks:
        n = sum(counts[s][t] for s in SPLITS)
        if n == 0:
            out.append(f"task {t} has no valid trajectory")
            continue
        out += [f"split: {s} is empty for task {t} ({n} trajectories, fraction {fractions[s]})"
                for s in SPLITS if fractions.get(s, 0) > 0 and counts[s][t] == 0]
    return out


def write_shards(batch_paths: Sequence[str], out_dir: str | os.PathLike[str], manifest_path: str | os.PathLike[str],
                 *, tasks: Sequence[str], config: dict[str, Any], split_fractions: dict[str, float],
                 shard_size: int = 1024, compression: dict[str, Any] | None = None, chunk_rows: int = 1,
                 progress: Callable[[int, int], None] | None = None, require_complete: bool = True) -> dict[str, Any]:
    """Write validated trajectories (trajectory_io batches) into shards; returns the manifest.

    Publishes (a new version beside the old ones, then the current pointer: versions.py) only a
    dataset in which every task has trajectories in every split of non-zero fraction
    (``require_complete``); otherwise raises IncompleteDataset and the published dataset stays
    as it was. One writer at a time per folder (the writer lock): a second one waits."""
    from trajectory_lib.core.fileio import exclusive_lock

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(out / versions.WRITER_LOCK):
        return _write_locked(batch_paths, out, Path(manifest_path), tasks, config, split_fractions, shard_size,
                             compression, chunk_rows, progress, require_complete)


def _write_locked(batch_paths: Sequence[str], out: Path, manifest_path: Path, tasks: Sequence[str],
                  config: dict[str, Any], split_fractions: dict[str, float], shard_size: int,
                  compression: dict[str, Any] | None, chunk_rows: int, progress: Callable[[int, int], None] | None,
                  require_complete: bool) -> dict[str, Any]:
    comp = DEFAULT_COMPRESSION if compression is None else compression
    batch_paths = sorted(batch_paths)
    sums = [sha256_file(p) for p in batch_paths]
    checksums = {"/".join(Path(p).parts[-2:]): h for p, h in zip(batch_paths, sums)}
    rows = _index(batch_paths)
    keys = [r.key_id for r in rows]
    dupes = [k for k, n in Counter(keys).items() if n > 1]
    if dupes:
        raise ValueError(f"{len(dupes)} key_ids appear in more than one trajectory, e.g. {dupes[:3]}")
    config_json = json.dumps(config, sort_keys=True, default=str)
    # everything a shard's bytes depend on besides its rows: a change rewrites the shard
    fixed = json.dumps({"config": config_json, "tasks": list(tasks), "split": split_fractions, "storage": comp,
                        "chunk_rows": chunk_rows, "code": __version__, "format": SHARD_FORMAT,
                        "limits": [PAPER_LOWER.tolist(), PAPER_UPPER.tolist()]}, sort_keys=True)
    published = _published_sha256(out)
    n_shards = -(-len(rows) // shard_size) if rows else 0
    entries = []
    cache: dict[int, Any] = {}
    for k in range(n_shards):
        part = rows[k * shard_size:(k + 1) * shard_size]
        sources = sorted({sums[r.batch] for r in part})  # the content of the trajectories it holds
        content_id = hashlib.sha256(("\n".join(r.key_id for r in part) + "|".join(sources) + fixed).encode()).hexdigest()
        # content-named: a rewrite never touches a file the current manifest names
        path = out / f"shard-{k:05d}-{content_id[:12]}.h5"
        if not _intact(path, content_id, published):
            _write_one(path, k, part, batch_paths, cache, comp, chunk_rows, tasks, config_json, checksums,
                       split_fractions, content_id)
        entries.append(_entry(path, part, split_fractions, len(tasks)))
        if progress:
            progress(k + 1, n_shards)
    manifest = _manifest(entries, tasks, split_fractions, config_json, comp, shard_size, chunk_rows)
    problems = completeness_problems(manifest["counts"], tasks, split_fractions) if require_complete else []
    if problems:
        for new_file in _unnamed_shards(out, versions.named_files(out)):  # what this attempt wrote
            new_file.unlink(missing_ok=True)
        raise IncompleteDataset(f"not published ({'; '.join(problems[:3])}"
                                f"{f'; {len(problems) - 3} more' if len(problems) > 3 else ''}): use more drawings "
                                "per class or other split fractions; the published dataset was left as it was")
    versions.publish(manifest, manifest_path)
    _fsync_dir(out)
    # strays of killed writes (no version names them); the older versions stay until gc
    for stale in _unnamed_shards(out, versions.named_files(out)) + list(out.glob("*.tmp")):
        stale.unlink(missing_ok=True)
    return manifest


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def stray_files(manifest_path: str | os.PathLike[str]) -> list[Path]:
    """Shard files next to the manifest that no published version names: left by a rewrite that
    stopped before it published (the published versions and their shards are still whole)."""
    folder = Path(manifest_path).parent
    return _unnamed_shards(folder, versions.named_files(folder))


def _unnamed_shards(folder: Path, named: set[str]) -> list[Path]:
    return sorted(p for p in folder.glob("shard-*.h5") if p.name not in named)


def _published_sha256(folder: Path) -> dict[str, str]:
    """{shard file: sha256} of every published version in the folder."""
    return {e["file"]: e["sha256"] for m in versions.manifests(folder).values() for e in m["shards"]}


def _intact(path: Path, content_id: str, published: dict[str, str]) -> bool:
    """Keep an existing shard only when a published manifest names it and its bytes still hash
    to that manifest's sha256 (a flipped byte keeps its content_id attribute but not its hash)."""
    return (path.name in published and path.exists() and sha256_file(path) == published[path.name]
            and _content_id(path) == content_id)


def _content_id(path: Path) -> str | None:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return str(f.attrs.get("content_id", ""))
    except OSError:
        return None  # unreadable: rewrite it


def _write_one(path: Path, index: int, part: list[_Row], batch_paths: Sequence[str], cache: dict[int, Any],
               comp: dict[str, Any], chunk_rows: int, tasks: Sequence[str], config_json: str, checksums: dict[str, str],
               split_fractions: dict[str, float], content_id: str) -> None:
    import h5py

    def batch(b: int) -> Any:
        if b not in cache:
            cache.clear()  # one batch file in memory at a time
            with np.load(batch_paths[b], allow_pickle=False) as z:
                cache[b] = {k: z[k] for k in ("joints", "pen", "stroke", "tip_xyz", "word", "countrycode")}
        return cache[b]

    n = len(part)
    joints = np.empty((n, N_MAX, 7), np.float32)
    pen = np.empty((n, N_MAX), np.uint8)
    stroke = np.empty((n, N_MAX), np.int16)
    tip = np.empty((n, N_MAX, 3), np.float32)
    words, ccs = [], []
    for i, r in enumerate(part):
        z = batch(r.batch)
        joints[i] = normalise_joints(z["joints"][r.row])
        pen[i], stroke[i], tip[i] = z["pen"][r.row], z["stroke"][r.row], z["tip_xyz"][r.row]
        words.append(str(z["word"][r.row]))
        ccs.append(str(z["countrycode"][r.row]))
    keys = [r.key_id for r in part]
    tmp = path.with_name(path.name + ".tmp")
    str_dt = h5py.string_dtype("utf-8")
    with h5py.File(tmp, "w") as f:
        for name, data in (("joints", joints), ("pen", pen), ("stroke", stroke), ("tip_xyz", tip)):
            f.create_dataset(name, data=data, chunks=(min(chunk_rows, n), *data.shape[1:]), track_times=False, **comp)
        f.create_dataset("label", data=np.array([r.label for r in part], np.int16), track_times=False)
        f.create_dataset("split", data=split_of(keys, split_fractions), track_times=False)
        for name, values in (("key_id", keys), ("word", words), ("countrycode", ccs)):
            f.create_dataset(name, data=np.array(values, dtype=object), dtype=str_dt, track_times=False)
        f.attrs.update({
            "format": SHARD_FORMAT, "joint_lower": PAPER_LOWER, "joint_upper": PAPER_UPPER, "n_max": N_MAX,
            "tasks": json.dumps(list(tasks)), "config": config_json, "code_version": __version__,
            "source_checksums": json.dumps(checksums, sort_keys=True),
            "split_fractions": json.dumps(split_fractions, sort_keys=True), "shard_index": index,
            "content_id": content_id})
    with open(tmp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _entry(path: Path, part: list[_Row], fractions: dict[str, float], n_tasks: int) -> dict[str, Any]:
    splits = split_of([r.key_id for r in part], fractions)
    counts = {s: {} for s in SPLITS}
    for r, s in zip(part, splits):
        d = counts[SPLITS[s]]
        d[str(r.label)] = d.get(str(r.label), 0) + 1
    return {"file": path.name, "n": len(part), "bytes": path.stat().st_size, "sha256": sha256_file(path),
            "content_id": _content_id(path), "counts": counts}


def _manifest(entries: list[dict[str, Any]], tasks: Sequence[str], fractions: dict[str, float], config_json: str,
              comp: dict[str, Any], shard_size: int, chunk_rows: int) -> dict[str, Any]:
    per: dict[str, dict[str, int]] = {s: {t: 0 for t in tasks} for s in SPLITS}
    for e in entries:
        for s, by_label in e["counts"].items():
            for label, n in by_label.items():
                per[s][tasks[int(label)]] += n
    total = sum(e["n"] for e in entries)
    # content + configuration, not file bytes (HDF5 files of equal content may differ in bytes)
    version = hashlib.sha256(("".join(e["content_id"] for e in entries) + config_json).encode()).hexdigest()[:16]
    return {"format": SHARD_FORMAT, "dataset_version": version, "n_trajectories": total,
            "n_shards": len(entries), "shard_size": shard_size, "tasks": list(tasks), "split_fractions": fractions,
            "counts": per, "bytes": sum(e["bytes"] for e in entries),
            "bytes_per_trajectory": (sum(e["bytes"] for e in entries) / total) if total else 0.0,
            "storage": {"chunk_trajectories": chunk_rows, **comp},
            "config_sha256": hashlib.sha256(config_json.encode()).hexdigest()[:16],
            "code_version": __version__, "shards": entries}


# --------------------------------------------------------------------------- verification


def verify(manifest_path: str | os.PathLike[str]) -> list[str]:
    """Every problem found (empty list: the dataset is sound)."""
    import h5py

    problems: list[str] = []
    manifest_path = Path(manifest_path)
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        return [f"{manifest_path}: cannot read the manifest ({exc})"]
    folder = manifest_path.parent
    tasks, fractions = manifest["tasks"], manifest["split_fractions"]
    seen: set[str] = set()
    totals: dict[str, Counter[str]] = {s: Counter() for s in SPLITS}
    for e in manifest["shards"]:
        path = folder / e["file"]
        if not path.exists():
            problems.append(f"{e['file']}: missing")
            continue
        if sha256_file(path) != e["sha256"]:
            problems.append(f"{e['file']}: sha256 differs from the manifest (corrupt or changed)")
        try:
            with h5py.File(path, "r") as f:
                problems += _check_shard(f, e, tasks, fractions, seen, totals)
        except (OSError, KeyError, ValueError) as exc:
            problems.append(f"{e['file']}: unreadable ({type(exc).__name__}: {exc})")
    for s in SPLITS:
        for t in tasks:
            if totals[s][t] != manifest["counts"][s][t]:
                problems.append(f"counts: {s}/{t} has {totals[s][t]}, manifest says {manifest['counts'][s][t]}")
    problems += completeness_problems(manifest["counts"], tasks, fractions)
    return problems


def _check_shard(f: Any, e: dict[str, Any], tasks: list[str], fractions: dict[str, float], seen: set[str],
                 totals: dict[str, Counter[str]]) -> list[str]:
    name, n, out = e["file"], e["n"], []
    shapes = {"joints": (n, N_MAX, 7), "pen": (n, N_MAX), "stroke": (n, N_MAX), "tip_xyz": (n, N_MAX, 3),
              "label": (n,), "split": (n,), "key_id": (n,), "word": (n,), "countrycode": (n,)}
    for ds, shape in shapes.items():
        if ds not in f:
            out.append(f"{name}: dataset {ds} missing")
        elif f[ds].shape != shape:
            out.append(f"{name}: {ds} has shape {f[ds].shape}, expected {shape}")
    if out:
        return out
    if f.attrs.get("format") != SHARD_FORMAT:
        out.append(f"{name}: format attribute {f.attrs.get('format')!r}")
    for i in range(0, n, 256):  # in blocks: never the whole shard in memory
        j = f["joints"][i:i + 256]
        if not np.isfinite(j).all() or j.min() < 0 or j.max() > 1:
            out.append(f"{name}: joints outside [0, 1] in rows {i}..{i + len(j) - 1}")
            break
        p = f["pen"][i:i + 256]
        if not np.isin(p, (0, 1)).all():
            out.append(f"{name}: pen values other than 0/1 in rows {i}..")
            break
        if (f["stroke"][i:i + 256] < -1).any():
            out.append(f"{name}: stroke index below -1")
            break
    labels = f["label"][:]
    if labels.min(initial=0) < 0 or labels.max(initial=0) >= len(tasks):
        out.append(f"{name}: label outside 0..{len(tasks) - 1}")
    keys = [k.decode() if isinstance(k, bytes) else str(k) for k in f["key_id"][:]]
    stored = f["split"][:]
    if not (stored == split_of(keys, fractions)).all():
        out.append(f"{name}: split differs from sha256(key_id) for {(stored != split_of(keys, fractions)).sum()} rows")
    dup = seen.intersection(keys)
    if dup:
        out.append(f"{name}: {len(dup)} key_ids also in an earlier shard")
    seen.update(keys)
    for s, lab in zip(stored.tolist(), labels.tolist()):
        if 0 <= lab < len(tasks) and s < 3:
            totals[SPLITS[s]][tasks[lab]] += 1
    return out


# --------------------------------------------------------------------------- reading


def to_radians(x: np.ndarray) -> np.ndarray:
    """Normalised joints -> radians (inverse of the shard's normalisation)."""
    return PAPER_LOWER + np.asarray(x) * (PAPER_UPPER - PAPER_LOWER)


def to_normalised(q: np.ndarray) -> np.ndarray:
    return normalise_joints(np.asarray(q))


class ShardDataset:
    """A PyTorch map-style Dataset streaming trajectories from the shards of a manifest.

    Only the per-sample label and split arrays are read up front; trajectories are read one at
    a time from lazily opened files (per worker process, at most ``max_open_files`` open).
    Works with ``DataLoader(num_workers > 0)``: each worker opens its own handles.
    Items: ``{"x": float32 (512, 7) normalised joints, "label": int64, "pen": uint8 (512,),
    "key_id": str}``.
    """

    def __init__(self, manifest_path: str | os.PathLike[str], split: str | None = "train",
                 labels: Sequence[int] | None = None, max_open_files: int = 4):
        import h5py

        self.manifest_path = Path(manifest_path)
        manifest = json.loads(self.manifest_path.read_text())
        self.tasks = manifest["tasks"]
        self.version = manifest["dataset_version"]
        self.files = [str(self.manifest_path.parent / e["file"]) for e in manifest["shards"]]
        want_split = None if split is None else SPLITS.index(split)
        index = []
        for k, path in enumerate(self.files):
            with h5py.File(path, "r") as f:
                lab, spl = f["label"][:], f["split"][:]
            keep = np.ones(len(lab), bool)
            if want_split is not None:
                keep &= spl == want_split
            if labels is not None:
                keep &= np.isin(lab, list(labels))
            rows = np.nonzero(keep)[0]
            index.append(np.column_stack([np.full(len(rows), k), rows, lab[rows]]))
        self._index = np.vstack(index).astype(np.int64) if index else np.zeros((0, 3), np.int64)
        self.max_open_files = max_open_files
        self._handles: dict[int, Any] = {}
        self._pid = -1

    def __len__(self) -> int:
        return len(self._index)

    def labels(self) -> np.ndarray:
        return self._index[:, 2].copy()

    def _file(self, k: int) -> Any:
        import h5py

        if self._pid != os.getpid():  # a forked DataLoader worker: never share handles
            self._handles, self._pid = {}, os.getpid()
        f = self._handles.pop(k, None)
        if f is None:
            if len(self._handles) >= self.max_open_files:
                oldest = next(iter(self._handles))
                self._handles.pop(oldest).close()
            f = h5py.File(self.files[k], "r")
        self._handles[k] = f  # most recently used last
        return f

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        k, row, label = (int(v) for v in self._index[i])
        f = self._file(k)
        key = f["key_id"][row]
        return {"x": torch.from_numpy(f["joints"][row]), "label": torch.tensor(label, dtype=torch.int64),
                "pen": torch.from_numpy(f["pen"][row]), "key_id": key.decode() if isinstance(key, bytes) else str(key)}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"], state["_pid"] = {}, -1
        return state

    def close(self) -> None:
        for f in self._handles.values():
            f.close()
        self._handles = {}


def iter_info(manifest: dict[str, Any]) -> Iterator[tuple[str, int, int, int]]:
    """(task, train, val, test) rows for a per-class table."""
    for t in manifest["tasks"]:
        yield t, manifest["counts"]["train"][t], manifest["counts"]["val"][t], manifest["counts"]["test"][t]
