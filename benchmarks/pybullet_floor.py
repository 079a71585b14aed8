"""How much of validation is pybullet itself? The floor under drawings/s per core.

    python benchmarks/pybullet_floor.py [--source DIR] [--drawings 64] [--repeats 5]

Plans real drawings, then times per state, over the same 512-step trajectories:
* the validator (``PybulletSession.validate``);
* the bare pybullet calls it cannot do without, in a loop that does nothing else: joint reset,
  pen-tip link state, collision detection, contact query (with the pen-canvas pair off
  throughout, so this is a lower bound of the validator's own pybullet work).
The bare loop times 512 is what validation costs per drawing even with zero Python around it,
so 1 / (that) caps validated drawings/s per core with IK and planning for free. CPU time,
medians over --repeats; the machine is shared, so compare within one run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.sketches.canvas import build_waypoint_set  # noqa: E402
from trajectory_lib.core.config import RunConfig  # noqa: E402
from trajectory_lib.pipeline import worker_for  # noqa: E402
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings, sample_source  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", type=Path)
    ap.add_argument("--drawings", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    shared = ROOT.parent / "shared" / "data" / "quickdraw-large"
    source = args.source or (shared if shared.is_dir() else sample_source())
    folder = source / "simplified" if (source / "simplified").is_dir() else source
    file = sorted(folder.glob("*.ndjson"))[0]
    cfg = RunConfig()
    w = worker_for(cfg)
    with tempfile.TemporaryDirectory() as tmp:
        ingest_file(file, "simplified", file.stem, drawings_out=Path(tmp) / "d", quarantine_out=Path(tmp) / "q")
        ws = build_waypoint_set(list(read_drawings(Path(tmp) / "d"))[: args.drawings], 0, cfg.canvas, cfg.pen)
    planned, _ = w.builder.build(ws, list(range(len(ws))))
    ps = list(planned.values())
    sim, pb = w.sim, w.sim.world.pb
    cid, body, arm, tip = sim.world.client, sim.world.body, sim.world.arm, sim.world.tip_link
    Q = [p.joints[:, :, None].tolist() for p in ps]
    n_states = sum(len(q) for q in Q)

    def validator() -> None:
        for p in ps:
            sim.validate(p.joints, p.pen, p.stroke, p.polylines)

    def bare() -> None:
        reset, link_state = pb.resetJointStatesMultiDof, pb.getLinkState
        detect, contacts = pb.performCollisionDetection, pb.getContactPoints
        # pen-canvas off throughout (the validator has it off only on pen-down steps): a lower bound
        pb.setCollisionFilterPair(body, sim.world.canvas, sim.world.pen_link, -1, 0, physicsClientId=cid)
        for states in Q:
            for q in states:
                reset(body, arm, q, physicsClientId=cid)
                link_state(body, tip, physicsClientId=cid)
                detect(physicsClientId=cid)
                contacts(bodyA=body, physicsClientId=cid)
        pb.setCollisionFilterPair(body, sim.world.canvas, sim.world.pen_link, -1, 1, physicsClientId=cid)

    def reset_only() -> None:
        for states in Q:
            for q in states:
                pb.resetJointStatesMultiDof(body, arm, q, physicsClientId=cid)

    rows = {}
    for name, fn in (("validator", validator), ("bare pybullet calls", bare), ("joint reset alone", reset_only)):
        runs = []
        for _ in range(args.repeats):
            t = time.process_time()
            fn()
            runs.append((time.process_time() - t) / n_states * 1e6)
        rows[name] = statistics.median(runs)
    print(f"\n{len(ps)} real trajectories of 512 states ({file.stem}), CPU time, median of {args.repeats}\n")
    print(f"{'loop':22} {'us/state':>9} {'ms/drawing':>11} {'cap dr/s/core':>14}")
    for name, us in rows.items():
        print(f"{name:22} {us:9.1f} {us * 512 / 1e3:11.2f} {1e6 / (us * 512):14.1f}")


if __name__ == "__main__":
    main()
