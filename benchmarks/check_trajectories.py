"""Acceptance check of a built dataset: validity, tip error, stroke samples, stroke end points.

    python benchmarks/check_trajectories.py --data-root DIR [--format simplified|raw]

Reads the build report, every trajectory batch and the waypoint files of a data root, and
recomputes from the stored arrays (not from the report): the share of valid drawings and the
rejection reasons; the max distance of pen-down tips (stored FK) to the commanded stroke
polylines; the fewest pen-down samples of any stroke; the max distance between each stroke's
first/last pen-down sample and the stroke's end points.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trajectory_lib.sketches.canvas import load_waypoint_set  # noqa: E402
from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.simulation.checks import points_polyline_distance  # noqa: E402
from trajectory_lib.dataset.trajectory_io import load_batch  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--format", default="simplified", choices=("simplified", "raw"))
    args = ap.parse_args()
    catalog = Catalog.load(args.data_root)
    report = json.loads(catalog.path("build_report", format=args.format).read_text())
    n_valid = n_rejected = 0
    reasons: Counter[str] = Counter()
    max_err = max_end = 0.0
    min_samples = 10**9
    categories = [c for c, r in report["categories"].items() if r["status"] == "ok"]
    for cat in categories:
        ws = load_waypoint_set(catalog.path("waypoints", format=args.format, category=cat))
        where = {k: i for i, k in enumerate(ws.key_id.tolist())}
        for path in report["categories"][cat]["trajectory_batches"]:
            b = load_batch(path)
            n_valid += len(b)
            n_rejected += len(b.rejected_key_id)
            reasons.update(b.rejected_reason.tolist())
            for n in range(len(b)):
                w = ws.drawing(where[str(b.key_id[n])])
                pen = b.pen[n].astype(bool)
                for k in range(int(w.stroke.max()) + 1):
                    poly = w.points[w.stroke == k]
                    on = np.nonzero(pen & (b.stroke[n] == k))[0]
                    min_samples = min(min_samples, len(on))
                    if len(on) == 0:
                        continue
                    tips = b.tip_xyz[n, on]
                    max_err = max(max_err, float(points_polyline_distance(tips, poly).max()))
                    max_end = max(max_end, float(np.linalg.norm(tips[0] - poly[0])), float(np.linalg.norm(tips[-1] - poly[-1])))
    total = n_valid + n_rejected
    print(f"categories: {len(categories)}; drawings: {total}; valid: {n_valid} ({100 * n_valid / max(total, 1):.2f}%)")
    print(f"rejections: {dict(reasons) or 'none'}")
    print(f"max pen-down tip error to the commanded stroke: {max_err * 1e3:.4f} mm")
    print(f"fewest pen-down samples of a stroke: {min_samples}")
    print(f"max distance of a stroke's first/last sample to its end points: {max_end * 1e3:.4f} mm")
    ok = total > 0 and n_valid >= 0.99 * total and max_err <= 1e-3 and min_samples >= 2
    print("acceptance (>= 99% valid, tip error <= 1 mm, >= 2 samples per stroke):", "PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
