"""Generated drawings per second through decode + feasibility check + time parameterisation + export.

    python benchmarks/generate_benchmark.py --data-root DATA [--n 64] [--rounds 3] [--latent 64]

Needs a published dataset and ``cvae-latent<k>@champion`` (README command 1 makes both). Per
round: ``generate_for_robot`` for n drawings of the first task from the prior, timed as a whole
and by stage (decode, check, timing, bag + sidecar + table + figure). The checks run on every
drawing; the timing and the bag only on the feasible ones, so the rate depends on the model:
a second line times the same stages on n dataset trajectories (all feasible) for comparison.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.export.ros2 import write_bag  # noqa: E402
from trajectory_lib.export.timing import time_parameterise  # noqa: E402
from trajectory_lib.generation.config import GenerateConfig  # noqa: E402
from trajectory_lib.generation.generate import generate_trajectories  # noqa: E402
from trajectory_lib.generation.run import dataset_scene, generate_for_robot  # noqa: E402
from trajectory_lib.model.registry import load_model, tracking_uri  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402
from trajectory_lib.simulation.feasibility import feasibility_session  # noqa: E402


def stages(model, tasks, manifest, cfg, joints_source: str, n: int) -> dict[str, float]:
    import h5py
    import json

    from trajectory_lib.robot.panda import denormalise_joints

    out = {}
    t = time.perf_counter()
    if joints_source == "model":
        q = generate_trajectories(model, tasks, tasks[0], n, 0).joints
    else:
        m = json.loads(Path(manifest).read_text())
        with h5py.File(Path(manifest).parent / m["shards"][0]["file"], "r") as f:
            q = denormalise_joints(f["joints"][:n].astype(np.float64))
    out["decode"] = time.perf_counter() - t
    scene, tip = dataset_scene(manifest)
    with feasibility_session(PandaModel(tip_offset=tip), scene, cfg.feasibility) as chk:
        t = time.perf_counter()
        ok = [chk.check(x).valid for x in q]
        out["check"] = time.perf_counter() - t
    t = time.perf_counter()
    timed = [time_parameterise(x, cfg.timing) for x, v in zip(q, ok) if v]
    out["timing"] = time.perf_counter() - t
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        write_bag(Path(tmp) / "bag", timed)
        out["bag"] = time.perf_counter() - t
    out["feasible"] = sum(ok)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--latent", type=int, default=64)
    a = ap.parse_args()
    torch.set_num_threads(2)
    catalog = Catalog.load(a.data_root)
    manifest = catalog.path("shard_manifest", format="simplified")
    uri = tracking_uri(catalog.path("model_registry"))
    model_uri = f"models:/cvae-latent{a.latent}@champion"
    model, meta = load_model(model_uri, uri, manifest_path=manifest)
    cfg = GenerateConfig.from_dict({**catalog.generate_defaults, "n": a.n})
    walls = []
    for _ in range(a.rounds):
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            generate_for_robot(model_uri, uri, manifest, meta["tasks"][0], cfg, Path(tmp) / "gen")
            walls.append(time.perf_counter() - t)
    w = statistics.median(walls)
    print(f"\ngenerate_for_robot, {a.n} drawings of {meta['tasks'][0]}, cvae-latent{a.latent}, median of {a.rounds}")
    print(f"{'whole run (load, decode, check, timing, bag, sidecar, table, figure)':<72}{w:>8.2f} s  "
          f"{a.n / w:>7.1f} drawings/s")
    print(f"\n{'stage':<12}{'model output':>16}{'dataset trajectories':>24}   (seconds for {a.n}; timing and bag: feasible only)")
    gen = stages(model, meta["tasks"], manifest, cfg, "model", a.n)
    data = stages(model, meta["tasks"], manifest, cfg, "dataset", a.n)
    for k in ("decode", "check", "timing", "bag"):
        print(f"{k:<12}{gen[k]:>16.3f}{data[k]:>24.3f}")
    print(f"{'feasible':<12}{gen['feasible']:>16d}{data['feasible']:>24d}")
    for name, s in (("model output", gen), ("dataset", data)):
        total = sum(s[k] for k in ("decode", "check", "timing", "bag"))
        print(f"{name}: {a.n / total:.1f} drawings/s through decode + check + timing + export")


if __name__ == "__main__":
    main()
