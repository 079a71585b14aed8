"""The acceptance build with both collision checks: same valid drawings, same joints?

    python benchmarks/compare_collision_checks.py [--source DIR] [--per-class N]

Runs the whole ``build-dataset`` flow twice on the same input (default: the embedded sample, as
``flow run pipeline`` builds it), once with ``run.validation.collision_check: certified`` and
once with ``exhaustive``, each into a fresh data root, then compares the published shards
drawing by drawing (by key_id): the valid sets, the joints (bit for bit) and the largest
pen-tip difference (certified: numpy kinematics checked against pybullet; exhaustive:
pybullet's own). Prints one line per comparison and exits 1 if the sets or joints differ.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _rows(root: Path) -> tuple[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    import h5py

    folder = root / "05_model_input" / "shards" / "simplified"
    version = json.loads((folder / "manifest.json").read_text())["dataset_version"]
    rows = {}
    for shard in sorted(folder.glob("*.h5")):
        with h5py.File(shard) as f:
            for key, joints, tip in zip(f["key_id"][:].astype(str), f["joints"][:], f["tip_xyz"][:]):
                rows[key] = (joints, tip)
    return version, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path)
    ap.add_argument("--per-class", type=int)
    args = ap.parse_args()
    from flows.build_dataset import build_dataset
    from flows.local_api import prefect_api

    out = {}
    with tempfile.TemporaryDirectory() as tmp, prefect_api():
        for check in ("certified", "exhaustive"):
            root = Path(tmp) / check
            t0 = time.perf_counter()
            build_dataset(source=str(args.source) if args.source else None, per_class=args.per_class,
                          data_root=str(root), overrides={"validation": {"collision_check": check}})
            out[check] = (*_rows(root), time.perf_counter() - t0)
    (va, a, ta), (vb, b, tb) = out["certified"], out["exhaustive"]
    same_set = set(a) == set(b)
    same_joints = same_set and all(np.array_equal(a[k][0], b[k][0]) for k in a)
    tip = max((float(np.abs(a[k][1] - b[k][1]).max()) for k in a if k in b), default=float("nan"))
    print(f"\ncertified: dataset {va}, {len(a)} valid drawings, build {ta:.1f} s")
    print(f"exhaustive: dataset {vb}, {len(b)} valid drawings, build {tb:.1f} s")
    print(f"same valid drawings: {same_set}; joints bit-identical: {same_joints}; "
          f"largest pen-tip difference {tip:.2e} m")
    return 0 if same_joints else 1


if __name__ == "__main__":
    sys.exit(main())
