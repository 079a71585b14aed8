"""What a planning batch pays before it plans, as a category file grows to paper scale.

    python benchmarks/batch_setup_benchmark.py [--drawings 50000] [--repeats 3]

A category's waypoint file holds all its drawings (trajectory_lib/sketches/canvas.py); each
batch of 128 plans a slice of it. This makes a waypoint file of real drawings (quickdraw-large's
first category, or the embedded sample's, repeated up to ``--drawings``) and times, for the last
batch of the file, medians of ``--repeats``:

* the way before 2026-12-18: ``np.load`` of every array, and the file's sha256 twice (the task's
  cache key in the flow process, the artifact's ``source_sha256`` in the worker);
* the way now: the per-point arrays memory-mapped and the batch's rows read; the digest comes
  from the ingest task's result, so nothing is hashed per batch;
* for scale, what planning and validating that batch costs (``plan_piece``, one process).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.core.config import RunConfig  # noqa: E402
from trajectory_lib.core.fileio import sha256_file  # noqa: E402
from trajectory_lib.sketches.canvas import WaypointSet, build_waypoint_set, load_waypoint_set, save_waypoint_set  # noqa: E402
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings, sample_source  # noqa: E402

BATCH = 128


def tiled(ws: WaypointSet, n: int) -> WaypointSet:
    """``ws`` repeated until it has at least ``n`` drawings (offsets shifted)."""
    k = -(-n // len(ws))
    m = len(ws.points)
    per_point = {f: np.concatenate([getattr(ws, f)] * k) for f in ("points", "pen_down", "stroke", "vertex")}
    per_drawing = {f: np.concatenate([getattr(ws, f)] * k) for f in ("key_id", "word", "countrycode", "label")}
    offsets = np.concatenate([[0]] + [ws.offsets[1:] + j * m for j in range(k)])
    return replace(ws, **per_point, **per_drawing, offsets=offsets)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drawings", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    large = ROOT.parent / "shared" / "data" / "quickdraw-large" / "simplified"
    source = large if large.is_dir() else sample_source() / "simplified"
    raw = sorted(source.glob("*.ndjson"))[0]
    cfg = RunConfig()
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        ingest_file(raw, "simplified", raw.stem, drawings_out=tmp / "d", quarantine_out=tmp / "q", per_class=None,
                    rdp_epsilon=cfg.ingest.rdp_epsilon)
        base = build_waypoint_set(read_drawings(tmp / "d"), 0, cfg.canvas, cfg.pen)
        small = save_waypoint_set(base, tmp / "small.npz")
        big = save_waypoint_set(tiled(base, args.drawings), tmp / "big.npz")
        n_big = len(load_waypoint_set(big))
        size_mb = big.stat().st_size / 1e6
        from trajectory_lib.pipeline import plan_piece

        plan_piece(small, 0, 4, cfg)  # warm-up: the worker's robot, planner and pybullet world
        rows: dict[str, list[float]] = {"before": [], "now": [], "plan": []}
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            with np.load(big) as z:
                _ = {k: z[k] for k in z.files}
            sha256_file(big)
            sha256_file(big)
            t1 = time.perf_counter()
            ws = load_waypoint_set(big)
            _ = [ws.drawing(i).points.sum() for i in range(n_big - BATCH, n_big)]
            t2 = time.perf_counter()
            piece = plan_piece(big, n_big - BATCH, n_big, cfg)
            rows["before"].append(t1 - t0)
            rows["now"].append(t2 - t1)
            rows["plan"].append(sum(piece.timing.values()))
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"\nbatch setup: the last {BATCH} drawings of a {n_big:,}-drawing waypoint file ({size_mb:.0f} MB, "
          f"{raw.stem}), median of {args.repeats}\n")
    print(f"{'per batch':58} {'seconds':>8} {'x planning':>11}")
    for key, label in (("before", "before: np.load of the file + its sha256 twice"),
                       ("now", "now: memory-mapped, the batch's rows read, no hashing"),
                       ("plan", "planning + validating the batch (1 process)")):
        print(f"{label:58} {med[key]:8.3f} {med[key] / med['plan']:11.2f}")


if __name__ == "__main__":
    main()
