"""Mini-batches for training from the HDF5 shards (dataset/shards.py owns the format).

Measured on the 2-core machine: through ``ShardDataset`` a sample costs ~0.4 ms of overhead;
h5py itself reads 64 rows in 1-3 ms either as one slice or as 8 slices of 8 rows (LZF
decoding, ~20-40 us a trajectory, dominates; reopening the dataset object per read doubled
it). So :class:`ShardBatches` reads *blocks*:

- the split's rows of each shard are cut into blocks of ``block_rows`` consecutive rows;
- an epoch shuffles the blocks (shards are sorted by class, so a batch gathers
  ``batch_size / block_rows`` blocks from anywhere in the dataset and mixes the classes), cuts
  the sequence into batches and reads each block with one slice read, then shuffles the rows
  within the batch;
- the order is a pure function of (seed, epoch): a resumed training sees the same batches.

It streams (only the label and split arrays are held in memory, and at most ``max_open_files``
shard files are open) or, with ``preload=True``, reads the split into memory once.
``preload="auto"`` (the default of the training loop) preloads a split of at most
``preload_max_bytes`` (1 GiB: ~75,000 trajectories) and streams a larger one, so a laptop-sized
dataset trains at the in-memory rate and a paper-sized one still fits in memory.

Streaming from the shards pays the LZF decode on every read: a batch of 64 costs ~3 ms against a
35-55 ms step, and it cannot overlap with the step (a reader thread gains nothing, as h5py holds
the GIL while decoding; a reader process takes a core from the two training threads), so it
trained at 82-103 % of the preloaded rate (benchmarks/train_benchmark.py). With ``stream_copy``
(a folder; the training task passes the catalog's ``training_cache`` of the dataset version) a
streaming split is first decoded once into an uncompressed ``<split>.npy`` there and then read
memory-mapped: a batch costs ~0.1 ms, the preloaded rate, with the page cache instead of the
process holding the data. The copy is written to a temporary name and renamed when complete;
one whose shape or dtype is not the split's is rewritten. Its rows follow this class's order, so
the batches are bit-equal to the shards' (tested).

Stream copy format (``training_cache`` in the catalog, one folder per dataset version)::

    <split>.npy   (N, 512, 7) float32, NumPy format 1.0, the split's ``joints`` rows in shard
                  order then row order (the order of ``ShardBatches._rows``); disposable
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajectory_lib.dataset.shards import SPLITS

Batch = tuple[torch.Tensor, torch.Tensor]  # x (B, T, 7) float32 normalised, label (B,) int64


class ShardBatches:
    """Batches of one split of a shard manifest: ``for x, label in source.epoch(seed, k)``."""

    def __init__(self, manifest_path: str | os.PathLike[str], split: str = "train", batch_size: int = 64, *,
                 block_rows: int = 8, preload: bool | str = False, tasks: Sequence[str] | None = None,
                 preload_max_bytes: int = 1 << 30, max_open_files: int = 8,
                 stream_copy: str | os.PathLike[str] | None = None):
        import h5py

        if split not in SPLITS:
            raise ValueError(f"split {split!r}: must be one of {list(SPLITS)}")
        self.manifest_path = Path(manifest_path)
        manifest = json.loads(self.manifest_path.read_text())
        self.tasks: list[str] = list(manifest["tasks"])
        if tasks is not None and list(tasks) != self.tasks:
            raise ValueError(f"dataset {self.manifest_path} has tasks {self.tasks}, expected {list(tasks)} "
                             "(same names in the same order: the label is the index)")
        self.dataset_version: str = manifest["dataset_version"]
        self.split, self.batch_size, self.block_rows = split, batch_size, block_rows
        self.files = [str(self.manifest_path.parent / e["file"]) for e in manifest["shards"]]
        self.max_open_files = max_open_files
        self._handles: dict[int, Any] = {}
        want = SPLITS.index(split)
        rows, labels, shard_of = [], [], []
        self.sample_shape: tuple[int, ...] = (0, 0)  # (n_steps, n_joints), from the shards
        for k, path in enumerate(self.files):
            with h5py.File(path, "r") as f:
                self._check_shard(f, path)
                keep = np.nonzero(f["split"][:] == want)[0]
                rows.append(keep)
                labels.append(f["label"][:][keep].astype(np.int64))
                shard_of.append(np.full(len(keep), k))
                self.sample_shape = tuple(f["joints"].shape[1:])
        self._rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        self._labels = np.concatenate(labels) if labels else np.zeros(0, np.int64)
        self._shard = np.concatenate(shard_of) if shard_of else np.zeros(0, np.int64)
        # blocks: [start, stop) into the arrays above, never crossing a shard
        starts = []
        for k in range(len(self.files)):
            idx = np.nonzero(self._shard == k)[0]
            starts += [(int(idx[i]), int(idx[min(i + block_rows, len(idx)) - 1]) + 1)
                       for i in range(0, len(idx), block_rows)]
        self._blocks = np.array(starts, np.int64).reshape(-1, 2)
        if preload == "auto":
            preload = len(self._rows) * int(np.prod(self.sample_shape or (0,))) * 4 <= preload_max_bytes
        self.preloaded = bool(preload)
        self._x: np.ndarray | None = None
        if preload:
            self._x = self._fill(np.empty((len(self._rows), *self.sample_shape), np.float32))
        elif stream_copy is not None and len(self._rows):
            self._x = self._open_stream_copy(Path(stream_copy) / f"{split}.npy")
        # where batches come from: "memory", "stream copy" (memory-mapped .npy) or "shards" (h5py)
        self.source = "memory" if preload else "stream copy" if self._x is not None else "shards"

    def _check_shard(self, f: Any, path: str) -> None:
        shard_tasks = json.loads(f.attrs["tasks"])
        if shard_tasks != self.tasks:
            raise ValueError(f"{path}: shard tasks {shard_tasks} differ from the manifest's {self.tasks}")

    def __len__(self) -> int:
        """Batches per epoch (the last one may be smaller)."""
        return -(-len(self._rows) // self.batch_size)

    @property
    def n_samples(self) -> int:
        return len(self._rows)

    def labels(self) -> np.ndarray:
        return self._labels.copy()

    def epoch(self, seed: int, epoch: int, shuffle: bool = True) -> Iterator[Batch]:
        """The batches of one epoch; the order depends only on (seed, epoch)."""
        rng = np.random.default_rng([seed, epoch])
        blocks = self._blocks[rng.permutation(len(self._blocks))] if shuffle else self._blocks
        order = np.concatenate([np.arange(a, b) for a, b in blocks]) if len(blocks) else np.zeros(0, np.int64)
        for i in range(0, len(order), self.batch_size):
            sel = order[i:i + self.batch_size]
            if shuffle:
                sel = sel[rng.permutation(len(sel))]
            yield self._read(sel), torch.from_numpy(self._labels[sel])

    def _read(self, sel: np.ndarray) -> torch.Tensor:
        """x for the sample indices ``sel``: one h5py slice read per contiguous run of a shard."""
        if self._x is not None:
            return torch.from_numpy(np.asarray(self._x[sel]))
        out = np.empty((len(sel), *self.sample_shape), np.float32)
        srt = np.argsort(sel, kind="stable")
        s = sel[srt]
        # runs: consecutive sample indices within one shard (a block, or blocks that touch)
        cut = np.nonzero((np.diff(s) != 1) | (np.diff(self._shard[s]) != 0))[0] + 1
        for run_pos in np.split(np.arange(len(s)), cut):
            idx = s[run_pos]
            out[srt[run_pos]] = _read_rows(self._joints(int(self._shard[idx[0]])), self._rows[idx])
        return torch.from_numpy(out)

    def _open_stream_copy(self, path: Path) -> np.ndarray | None:
        """The split's joints memory-mapped from ``path``, written from the shards if absent;
        None (stream from the shards, with a warning) when it cannot be written, e.g. a full disk
        or a concurrent prune of the folder."""
        shape = (len(self._rows), *self.sample_shape)
        try:
            x = np.load(path, mmap_mode="r")
            if x.shape == shape and x.dtype == np.float32:
                return x
        except (OSError, ValueError):  # absent, or not a whole .npy
            pass
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=shape)
            self._fill(out)
            out.flush()
            del out
            os.replace(tmp, path)
            return np.load(path, mmap_mode="r")
        except OSError as exc:
            import warnings

            warnings.warn(f"stream copy {path} not written ({exc}): streaming from the shards", stacklevel=3)
            return None
        finally:
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)

    def _fill(self, x: np.ndarray) -> np.ndarray:
        """Decode the split's joints from the shards into ``x`` (then close the shards)."""
        for k in range(len(self.files)):
            idx = np.nonzero(self._shard == k)[0]
            d = self._joints(k)
            for i in range(0, len(idx), 256):  # bounded temporary memory
                part = idx[i:i + 256]
                x[part] = _read_rows(d, self._rows[part])
        self.close()
        return x

    def _joints(self, k: int) -> Any:
        """The joints dataset of shard k (at most ``max_open_files`` files open, LRU)."""
        import h5py

        entry = self._handles.pop(k, None)
        if entry is None:
            if len(self._handles) >= self.max_open_files:
                self._handles.pop(next(iter(self._handles)))[0].close()
            f = h5py.File(self.files[k], "r")
            entry = (f, f["joints"])
        self._handles[k] = entry  # most recently used last
        return entry[1]

    def close(self) -> None:
        for f, _ in self._handles.values():
            f.close()
        self._handles = {}

    def __enter__(self) -> "ShardBatches":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _read_rows(joints: Any, rows: np.ndarray) -> np.ndarray:
    """joints[rows] for ascending rows of one h5py dataset: one slice read when the rows are
    dense (the span's few rows of other splits are decoded and dropped), else one read per
    row (a sparse split such as val: decoding the rows between would cost more)."""
    lo, hi = int(rows[0]), int(rows[-1]) + 1
    if hi - lo <= 2 * len(rows):
        return joints[lo:hi][rows - lo]
    return np.stack([joints[r] for r in rows.tolist()])


def prune_stream_copies(keep: str | os.PathLike[str]) -> list[Path]:
    """Delete the stream copies of other dataset versions (the folders beside ``keep``); a
    training still reading one keeps its memory map (POSIX unlink semantics). Returns them."""
    import shutil

    keep = Path(keep)
    gone = [p for p in keep.parent.glob("*") if p.is_dir() and p.name != keep.name] if keep.parent.is_dir() else []
    for p in gone:
        shutil.rmtree(p, ignore_errors=True)
    return gone


def split_moments(data: ShardBatches) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-joint mean and std over every sample and step of a split, and each task's mean
    trajectory, in one pass in float64 (cvae.py's fit space): ((J,), (J,), (T, L, J))."""
    n_tasks = len(data.tasks)
    task_sum = np.zeros((n_tasks, *data.sample_shape))
    counts = np.zeros(n_tasks)
    s1 = np.zeros(data.sample_shape[-1])
    s2 = np.zeros_like(s1)
    for x, label in data.epoch(0, 0, shuffle=False):
        xd = x.numpy().astype(np.float64)
        lab = label.numpy()
        np.add.at(task_sum, lab, xd)
        counts += np.bincount(lab, minlength=n_tasks)
        flat = xd.reshape(-1, xd.shape[-1])
        s1 += flat.sum(0)
        s2 += np.square(flat).sum(0)
    n = max(counts.sum() * data.sample_shape[0], 1)
    mean = s1 / n
    std = np.sqrt(np.maximum(s2 / n - mean ** 2, 0.0))
    return mean, std, task_sum / np.maximum(counts, 1)[:, None, None]
