"""Figure benchmark: the wall time of each figure the main job and the tests draw, on inputs of the
main job's shape (8 tasks; synthetic paths and rasters: the drawing cost depends on the counts,
not on the values).

    python benchmarks/figure_benchmark.py [--repeats 5] [--tree DIR]

``--tree DIR`` imports ``trajectory_lib`` from DIR instead of this checkout (a before/after: ``git
worktree add /tmp/base HEAD``, then the same command with and without ``--tree /tmp/base``, the two
alternated). Prints a table: figure, median and min-max seconds over --repeats (the first call,
which imports matplotlib, is left out).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

TASKS = ["apple", "ant", "cactus", "candle", "crab", "duck", "face", "pig"]


def _inputs(T: np.ndarray) -> dict:
    rng = np.random.default_rng(0)

    def feasibility(i: int) -> SimpleNamespace:
        th = np.linspace(0, 2 * np.pi, 512)
        r = 0.04 + 0.08 * rng.random()
        canvas = np.stack([r * np.cos(th), r * np.sin(th), np.where(th < 5, 0.0, 0.03)], 1)
        ok = i % 4 != 0
        return SimpleNamespace(tips=canvas @ T[:3, :3].T + T[:3, 3], pen_down=th < 5, valid=ok,
                               reason="" if ok else "collision", step=100)

    def ready(n: int) -> SimpleNamespace:
        f = [feasibility(i) for i in range(n)]
        return SimpleNamespace(feasibility=f, timed=[1 if x.valid else None for x in f],
                               n_feasible=sum(x.valid for x in f))

    rasters = {s: SimpleNamespace(rasters=(rng.random((8 * 64, 32, 32)) > 0.93).astype(np.float32),
                                  label=np.repeat(np.arange(8), 64))
               for s in ("real-test", "reconstruction", "prior", "parzen")}
    rows = [{"source": s, "task": t, "recognised": 0.5} for s in rasters for t in [*TASKS, "all"]]
    table2 = [dict(split="test", condition="clean", recipe=recipe, latent=lat, task=t, label=k,
                   path_accuracy_cm_mean=rng.random(), path_accuracy_cm_std=0.1,
                   path_repeatability_cm_mean=0.5, path_repeatability_cm_std=0.1)
              for recipe, lats in (("fit", (64,)), ("fit+refined", (64,)), ("pca", (64,)), ("task-mean", (0,)))
              for lat in lats for k, t in enumerate(TASKS)]
    joints = {"command_joints": rng.random((8, 512, 7)) * 2 - 1, "path_joints": rng.random((8, 10, 512, 7)) * 2 - 1,
              "label": np.arange(8), "command_tip": rng.random((8, 512, 3)) * 0.2 + T[:3, 3],
              "path_tip": rng.random((8, 10, 512, 3)) * 0.2 + T[:3, 3]}
    return {"readies": [(t, ready(8)) for t in TASKS], "ready64": ready(64), "rasters": rasters, "rows": rows,
            "table2": table2, "joints": joints}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tree", type=Path, default=None, help="import trajectory_lib from this tree")
    args = ap.parse_args()
    if args.tree:
        sys.path.insert(0, str(args.tree.resolve()))
    import pandas as pd

    from trajectory_lib.core.config import CanvasConfig
    from trajectory_lib.evaluation import plots as ev
    from trajectory_lib.generation import plots as gen
    from trajectory_lib.sketches.canvas import world_T_canvas

    T = world_T_canvas(CanvasConfig())
    x = _inputs(T)
    out = Path(tempfile.mkdtemp(prefix="figure-bench-"))
    figures = {
        "feasibility grid (8 tasks x 8)": lambda: gen.feasibility_grid(x["readies"], T, "t", out / "grid.png"),
        "generated on canvas (64)": lambda: gen.generated_on_canvas(x["ready64"], T, "t", out / "gen.png"),
        "samples beside real (8 tasks x 4 sources x 6)": lambda: gen.samples_beside_real(
            x["rasters"], TASKS, list(x["rasters"]), x["rows"], "t", out / "samples.png"),
        "accuracy bars (4 recipes)": lambda: ev.accuracy_bars(pd.DataFrame(x["table2"]), out / "bars.png"),
        "joints vs command": lambda: ev.joints_vs_command(x["joints"], TASKS, "t", out / "joints.png"),
        "paths on canvas (8 tasks)": lambda: ev.paths_on_canvas(x["joints"], TASKS, T, "t", out / "paths.png"),
    }
    print(f"trajectory_lib from {Path(ev.__file__).parents[2]}; {args.repeats} repeats, medians (min-max) in s")
    print("| figure | median | min-max |\n|---|---|---|")
    for name, draw in figures.items():
        draw()  # matplotlib's import and font cache
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            draw()
            times.append(time.perf_counter() - t)
        print(f"| {name} | {statistics.median(times):.2f} | {min(times):.2f}-{max(times):.2f} |", flush=True)


if __name__ == "__main__":
    main()
