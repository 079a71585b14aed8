"""build-dataset on a local Dask cluster (prefect-dask): 1 worker vs 2, and a projection.

    python benchmarks/dask_scaling.py [--source DIR] [--categories 8] [--per-category 128] [--repeats 3]

Each round runs the whole ``build-dataset`` flow (fresh data root, no cache) with its planning
batches on an existing ``distributed.LocalCluster`` of 1 and then 2 worker processes (1 thread
each), on the same drawings (quickdraw-large when ../shared is there, else the embedded sample).
Prints the median wall time, drawings/s, the 2-worker speed-up and efficiency, then projects the
paper's 8 x 50,000 drawings onto N such 2-core machines (see the assumptions printed with it).
On this 2-core VM two workers also compete with the flow process itself, so the measured
efficiency is a lower bound of what a cluster of separate machines gives.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAPER_DRAWINGS = 8 * 50_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path)
    ap.add_argument("--categories", type=int, default=8)
    ap.add_argument("--per-category", type=int, default=128)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from distributed import LocalCluster

    from flows.build_dataset import build_dataset
    from flows.local_api import prefect_api
    from trajectory_lib.sketches.quickdraw import sample_source

    shared = ROOT.parent / "shared" / "data" / "quickdraw-large"
    source = args.source or (shared if shared.is_dir() else sample_source())
    cats = sorted(p.stem for p in (source / "simplified").glob("*.ndjson"))[: args.categories]
    walls: dict[int, list[float]] = {1: [], 2: []}
    valid = 0
    with prefect_api(), tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for workers in (1, 2):
                root = Path(tmp) / f"r{r}w{workers}"
                with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
                    t0 = time.perf_counter()
                    result = build_dataset(source=str(source), categories=cats, per_class=args.per_category,
                                           data_root=str(root), overrides={"execution": {
                                               "dask_address": cluster.scheduler_address,
                                               "batch_size": args.batch_size}})
                    walls[workers].append(time.perf_counter() - t0)
                valid = result["dataset"]["n_trajectories"]
                shutil.rmtree(root, ignore_errors=True)
    n = args.categories * args.per_category
    w1, w2 = statistics.median(walls[1]), statistics.median(walls[2])
    speedup = w1 / w2
    print(f"\nbuild-dataset on a local Dask cluster: {n} drawings ({len(cats)} categories of {source.name}), "
          f"{valid} valid, batches of {args.batch_size}, median of {args.repeats} rounds\n")
    print(f"{'workers':>8} {'wall s':>8} {'drawings/s':>11}")
    for w, wall in ((1, w1), (2, w2)):
        print(f"{w:>8} {wall:8.1f} {n / wall:11.1f}")
    print(f"speed-up 1 -> 2 workers: {speedup:.2f}x (efficiency {speedup / 2:.0%})")
    rate_machine = n / w2  # drawings/s of one 2-core machine running 2 workers (fixed costs included)
    print(f"\nprojection, the paper's {PAPER_DRAWINGS:,} drawings (8 x 50,000), one machine = 2 cores = 2 workers")
    print("assumptions: per-machine rate as measured here with 2 workers (fixed costs included, so it is")
    print("conservative for long runs); each added machine scales with the measured 2-worker efficiency")
    print(f"{'machines':>9} {'workers':>8} {'hours':>7}")
    for machines in (1, 2, 4, 8, 16, 32):
        eff = 1.0 if machines == 1 else speedup / 2
        hours = PAPER_DRAWINGS / (rate_machine * (1 + (machines - 1) * eff)) / 3600
        print(f"{machines:>9} {2 * machines:>8} {hours:7.2f}")


if __name__ == "__main__":
    main()
