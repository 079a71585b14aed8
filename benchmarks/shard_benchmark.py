"""Shard benchmark: write/read throughput and size for the chunking and compression options.

    python benchmarks/shard_benchmark.py [--trajectories 2048] [--repeats 3] [--read-passes 1]

Input: real trajectories (the embedded sample planned once, then repeated with fresh key_ids
to reach --trajectories; the arrays are real robot trajectories). For each storage option it
writes the shards, then reads every sample once through ShardDataset in shuffled order and
through a DataLoader with 2 workers, and reports trajectories/s, MB/s (of decoded data) and
bytes per trajectory. Then the peak RSS of a process reading a dataset 4x larger than its file
cache, and of one reading the dataset at half that size: they should match (RSS flat in size).
Medians over --repeats.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.dataset import shards as sh  # noqa: E402
from trajectory_lib.dataset.trajectory_io import TrajectoryBatch, load_batch, save_batch  # noqa: E402

OPTIONS = {
    "none, chunk 1": ({}, 1),
    "lzf+shuffle, chunk 1": ({"compression": "lzf", "shuffle": True}, 1),
    "gzip1+shuffle, chunk 1": ({"compression": "gzip", "compression_opts": 1, "shuffle": True}, 1),
    "gzip4+shuffle, chunk 1": ({"compression": "gzip", "compression_opts": 4, "shuffle": True}, 1),
    "gzip4+shuffle, chunk 16": ({"compression": "gzip", "compression_opts": 4, "shuffle": True}, 16),
}
SAMPLE_BYTES = 512 * 7 * 4 + 512 + 512 * 2 + 512 * 3 * 4  # decoded per trajectory


def real_batches(n: int, tmp: Path) -> list[str]:
    """Plan the embedded sample once, then replicate the real trajectories with new key_ids."""
    from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set
    from trajectory_lib.core.config import RunConfig
    from trajectory_lib.pipeline import plan_and_validate
    from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings, sample_source

    cfg = RunConfig()
    src = sample_source() / "simplified"
    base = []
    for label, cat in enumerate(("apple", "star", "fish", "cat")):
        ingest_file(src / f"{cat}.ndjson", "simplified", cat, drawings_out=tmp / f"{cat}.d", quarantine_out=tmp / f"{cat}.q")
        ws = build_waypoint_set(read_drawings(tmp / f"{cat}.d"), label, cfg.canvas, cfg.pen)
        plan_and_validate(save_waypoint_set(ws, tmp / f"{cat}.npz"), 0, len(ws), cfg, tmp / f"{cat}.t.npz")
        base.append(load_batch(tmp / f"{cat}.t.npz"))
    out, made, rep = [], 0, 0
    while made < n:
        for b in base:
            k = min(len(b), n - made)
            if k <= 0:
                break
            nb = TrajectoryBatch(**{**b.__dict__, **{f: getattr(b, f)[:k] for f in
                                                     ("joints", "pen", "stroke", "tip_xyz", "label", "word", "countrycode")},
                                    "key_id": np.array([f"{rep}-{key}" for key in b.key_id[:k]])})
            out.append(str(save_batch(nb, tmp / f"rep{rep}-{b.word[0]}.npz")))
            made += k
        rep += 1
    return out


def write_bench(batches, comp, chunk, root: Path) -> tuple[float, dict]:
    if root.exists():
        shutil.rmtree(root)
    t0 = time.perf_counter()
    m = sh.write_shards(batches, root, root / "manifest.json", tasks=["apple", "star", "fish", "cat"], config={},
                        split_fractions={"train": 0.8, "val": 0.1, "test": 0.1}, shard_size=1024, compression=comp,
                        chunk_rows=chunk)
    return time.perf_counter() - t0, m


def read_bench(root: Path, workers: int) -> float:
    import torch

    ds = sh.ShardDataset(root / "manifest.json", split=None)
    t0 = time.perf_counter()
    if workers == 0:
        for i in np.random.default_rng(0).permutation(len(ds)):
            ds[int(i)]
    else:
        for _ in torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=workers):
            pass
    return len(ds) / (time.perf_counter() - t0)


RSS_CHILD = """
import sys, resource, torch
from trajectory_lib.dataset.shards import ShardDataset
ds = ShardDataset(sys.argv[1], split=None, max_open_files=1)
for batch in torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=0):
    pass
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def peak_rss_mb(manifest: Path) -> float:
    out = subprocess.run([sys.executable, "-c", RSS_CHILD, str(manifest)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trajectories", type=int, default=2048)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="shardbench-"))
    try:
        batches = real_batches(args.trajectories, tmp)
        rows = []
        for name, (comp, chunk) in OPTIONS.items():
            w, r0, r2, size = [], [], [], 0
            for _ in range(args.repeats):
                dt, m = write_bench(batches, comp, chunk, tmp / "shards")
                w.append(m["n_trajectories"] / dt)
                size = m["bytes_per_trajectory"]
                r0.append(read_bench(tmp / "shards", 0))
                r2.append(read_bench(tmp / "shards", 2))
            rows.append((name, statistics.median(w), statistics.median(r0), statistics.median(r2), size))
        # RSS: dataset 4x the reader's one-file cache (4 shards of 1024) vs half of it
        big = write_bench(batches, sh.DEFAULT_COMPRESSION, 1, tmp / "rss_big")[1]
        half = write_bench(batches[: len(batches) // 2], sh.DEFAULT_COMPRESSION, 1, tmp / "rss_half")[1]
        rss_big, rss_half = peak_rss_mb(tmp / "rss_big" / "manifest.json"), peak_rss_mb(tmp / "rss_half" / "manifest.json")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    mb = SAMPLE_BYTES / 1e6
    print(f"\nshard benchmark: {args.trajectories} real trajectories, shards of 1024, median of {args.repeats}\n")
    head = f"{'option':26} {'write tr/s':>10} {'write MB/s':>10} {'read tr/s':>10} {'read MB/s':>9} {'read 2w tr/s':>12} {'bytes/traj':>10}"
    print(head)
    print("-" * len(head))
    for name, w, r0, r2, size in rows:
        print(f"{name:26} {w:10.0f} {w * mb:10.1f} {r0:10.0f} {r0 * mb:9.1f} {r2:12.0f} {size:10.0f}")
    print(f"\nuncompressed payload: {SAMPLE_BYTES} bytes per trajectory")
    print(f"peak RSS reading {big['n_trajectories']} trajectories ({big['n_shards']} shards, 1 open file): {rss_big:.0f} MB; "
          f"{half['n_trajectories']} trajectories: {rss_half:.0f} MB")
    print(json.dumps({"rows": rows, "rss_big_mb": rss_big, "rss_half_mb": rss_half}))


if __name__ == "__main__":
    main()
