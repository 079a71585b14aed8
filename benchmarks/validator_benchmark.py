"""Certified vs exhaustive collision check: time per drawing, pybullet work per drawing, verdicts.

    python benchmarks/validator_benchmark.py [--source DIR] [--drawings 256] [--repeats 3]

Plans real drawings (quickdraw-large when ../shared is there, else the embedded sample; 8
categories), then validates the same trajectories with ``collision_check: exhaustive`` (a
pybullet contact query at each of the 512 states) and ``certified`` (conservative advancement:
every state and the motion between states, ``simulation/certified.py``), interleaved per
repeat. Prints per check: CPU ms per drawing (median over repeats), validated drawings/s per
core from it, the mean pybullet configurations per drawing (exhaustive: the states it checks;
certified: the joint settings it makes, for its exact distance queries and its tip cross-checks),
the certified check's mean ``getClosestPoints`` calls, and whether the verdicts agree.
The machine is shared: compare within one run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.core.config import RunConfig  # noqa: E402
from trajectory_lib.pipeline import worker_for  # noqa: E402
from trajectory_lib.simulation.validator import ValidationConfig, Validator  # noqa: E402
from trajectory_lib.simulation.world import PybulletWorld  # noqa: E402
from trajectory_lib.sketches.canvas import build_waypoint_set  # noqa: E402
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings, sample_source  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path)
    ap.add_argument("--drawings", type=int, default=256, help="in all, spread over 8 categories")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    shared = ROOT.parent / "shared" / "data" / "quickdraw-large"
    source = args.source or (shared if shared.is_dir() else sample_source())
    folder = source / "simplified" if (source / "simplified").is_dir() else source
    files = sorted(folder.glob("*.ndjson"))[:8]
    cfg = RunConfig()
    w = worker_for(cfg)
    drawings = []
    with tempfile.TemporaryDirectory() as tmp:
        for file in files:
            ingest_file(file, "simplified", file.stem, drawings_out=Path(tmp) / file.name, quarantine_out=Path(tmp) / "q")
            drawings += list(read_drawings(Path(tmp) / file.name))[: args.drawings // len(files)]
    ws = build_waypoint_set(drawings, 0, cfg.canvas, cfg.pen)
    planned, _ = w.builder.build(ws, list(range(len(ws))))
    ps = [planned[i] for i in sorted(planned)]
    checks = {}
    worlds = []
    for name in ("exhaustive", "certified"):
        world = PybulletWorld(w.robot, w.scene).__enter__()
        worlds.append(world)
        checks[name] = Validator(world, ValidationConfig(collision_check=name))  # type: ignore[arg-type]
    times: dict[str, list[float]] = {name: [] for name in checks}
    results: dict[str, list] = {}
    certifier = checks["certified"].certifier
    assert certifier is not None
    exact_calls: list[int] = []
    for r in range(args.repeats):
        for name, sim in checks.items():
            t = time.process_time()
            out = []
            for p in ps:
                out.append(sim.validate(p.joints, p.pen, p.stroke, p.polylines))
                if name == "certified" and r == 0:
                    exact_calls.append(certifier.exact_queries)
            times[name].append((time.process_time() - t) / len(ps))
            results[name] = out
    for world in worlds:
        world.__exit__(None, None, None)

    agree = [(a.valid, a.reason) for a in results["exhaustive"]] == [(b.valid, b.reason) for b in results["certified"]]
    valid = sum(r.valid for r in results["exhaustive"])
    print(f"\n{len(ps)} real trajectories of 512 states ({len(files)} categories of {source.name}), {valid} valid; "
          f"CPU time, median of {args.repeats}; verdicts {'agree' if agree else 'DIFFER'}\n")
    print(f"{'check':12} {'ms/drawing':>11} {'dr/s/core':>10} {'configs/drawing':>16} {'getClosestPoints':>17}")
    base = statistics.median(times["exhaustive"])
    for name in checks:
        ms = statistics.median(times[name]) * 1e3
        configs = np.mean([r.queries for r in results[name]])
        extra = f"{np.mean(exact_calls):17.1f}" if name == "certified" else f"{'-':>17}"
        print(f"{name:12} {ms:11.2f} {1e3 / ms:10.1f} {configs:16.1f} {extra}   ({ms / (base * 1e3):.2f}x)")


if __name__ == "__main__":
    main()
