"""Cost of the robot-drawing GIF (export/animation.py) per drawing, at the catalog's settings.

    python benchmarks/animation_benchmark.py [--drawings 6] [--frames 24] [--width 320] [--height 240]

Plans and validates real drawings of the embedded sample (no data root needed), then renders each
as `flow run generate` does: one pybullet world, TinyRenderer, the trace depth-tested, the GIF
written. Prints one row per drawing and the median; the target (issue 34) is <= 2 s a drawing on
the 2-core machine. Time it alone: a training or the tests beside it halve it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.core.config import CanvasConfig, RunConfig  # noqa: E402
from trajectory_lib.export.timing import TimingConfig, time_parameterise  # noqa: E402
from trajectory_lib.generation.config import GenerateConfig  # noqa: E402
from trajectory_lib.pipeline import plan_and_validate  # noqa: E402
from trajectory_lib.planning.scene import SceneConfig  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402
from trajectory_lib.simulation.feasibility import FeasibilityChecker, FeasibilityConfig  # noqa: E402
from trajectory_lib.simulation.world import PybulletWorld  # noqa: E402
from trajectory_lib.sketches.canvas import build_waypoint_set, save_waypoint_set  # noqa: E402
from trajectory_lib.sketches.quickdraw import ingest_file, read_drawings, sample_source  # noqa: E402


def planned_joints(n: int, tmp: Path, cfg: RunConfig) -> list[np.ndarray]:
    """Joint trajectories of the first n drawings of the sample's first category."""
    src = sorted((sample_source() / "simplified").glob("*.ndjson"))[0]
    ingest_file(src, "simplified", src.stem, drawings_out=tmp / "d", quarantine_out=tmp / "q")
    ws = build_waypoint_set(read_drawings(tmp / "d"), 0, cfg.canvas, cfg.pen)
    batch = plan_and_validate(save_waypoint_set(ws, tmp / "w.npz"), 0, n, cfg, tmp / "t.npz")["path"]
    return list(np.load(batch)["joints"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drawings", type=int, default=6)
    p.add_argument("--frames", type=int)
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    args = p.parse_args()
    anim = GenerateConfig.from_dict(Catalog.load().generate_defaults).animation
    anim = replace(anim, **{k: v for k, v in (("frames", args.frames), ("width", args.width),
                                              ("height", args.height)) if v is not None})
    cfg = RunConfig()
    canvas = CanvasConfig(**{**asdict(cfg.canvas), "center_xyz": tuple(cfg.canvas.center_xyz)})
    scene = SceneConfig.from_dict(canvas, asdict(cfg.scene))
    robot = PandaModel(tip_offset=cfg.pen.tip_offset)
    from trajectory_lib.export.animation import DrawingAnimator

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        drawings = planned_joints(args.drawings, tmp, cfg)
        rows = []
        with PybulletWorld(robot, scene) as world:
            checker = FeasibilityChecker(world, FeasibilityConfig())
            animator = DrawingAnimator(world, anim)
            for i, q in enumerate(drawings):
                check = checker.check(q)
                times = time_parameterise(q, TimingConfig()).step_times(len(q))
                t0 = time.perf_counter()
                out = animator.render(q, check.tips, check.pen_down, times, tmp / f"{i}.gif")
                rows.append((i, time.perf_counter() - t0, out.stat().st_size, float(times[-1])))
    print(f"animation: {anim.frames} frames of {anim.width} x {anim.height} px, {len(rows)} drawings")
    print(f"{'drawing':>8} {'seconds':>8} {'ms/frame':>9} {'KiB':>6} {'drawing s':>10}")
    for i, s, size, duration in rows:
        print(f"{i:>8} {s:>8.2f} {1000 * s / anim.frames:>9.1f} {size / 1024:>6.0f} {duration:>10.2f}")
    med = statistics.median(s for _, s, _, _ in rows)
    print(f"{'median':>8} {med:>8.2f} {1000 * med / anim.frames:>9.1f}")


if __name__ == "__main__":
    main()
