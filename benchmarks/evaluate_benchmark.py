"""Wall time of the ISO 9283 evaluation (training not counted), at the paper's sample counts.

    python benchmarks/evaluate_benchmark.py --data-root DATA [--rounds 3] [--loss paper]

Needs a data root with a published dataset and the four champions of ``--loss`` (README
command 1 makes them under ./data). Per round: each model scored alone (``evaluate_part``:
commands, 30 pose + 10 path samples per command, three input conditions on the test split and
the clean train split, geometric pairing, reconstruction, interpolation), then the tables and
figures of all four (``publish``). Also one stage breakdown for latent 64. Prints medians.
Target (issue 10): the whole Table 2 for four models in under 30 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.evaluation import run  # noqa: E402
from trajectory_lib.evaluation.config import EvalConfig  # noqa: E402
from trajectory_lib.model.registry import tracking_uri  # noqa: E402


def stages(model_uri: str, uri: str, manifest: Path, cfg: EvalConfig) -> dict[str, float]:
    """Seconds per stage of one model's scoring (clean test split only)."""
    import numpy as np

    from trajectory_lib.evaluation.sampling import Sampler
    from trajectory_lib.metrics import iso9283
    from trajectory_lib.model.registry import load_model

    out = {}
    t = time.perf_counter()
    model, _ = load_model(model_uri, uri, manifest_path=manifest)
    out["load model"] = time.perf_counter() - t
    t = time.perf_counter()
    cs = run.choose_commands(manifest, "test", cfg.commands_per_task)
    out["choose commands"] = time.perf_counter() - t
    s = Sampler(model, cs.canvas_R_world, cfg.batch_size)
    g = torch.Generator().manual_seed(0)
    t = time.perf_counter()
    x = s.posterior(cs.x, cs.label, cfg.pose_samples + cfg.path_samples, g)
    out["encode + decode (40 per command)"] = time.perf_counter() - t
    t = time.perf_counter()
    poses = s.poses(x)
    cmd = s.poses(cs.x)
    out["FK + tilt"] = time.perf_counter() - t
    t = time.perf_counter()
    tip = np.moveaxis(poses.tip[:, :cfg.pose_samples], 1, 0)
    iso9283.pose_accuracy(tip, cmd.tip), iso9283.pose_repeatability(tip)
    out["pose characteristics"] = time.perf_counter() - t
    t = time.perf_counter()
    iso9283.plane_crossings(poses.tip[:, cfg.pose_samples:], cmd.tip, cfg.geometric_window)
    out["geometric pairing"] = time.perf_counter() - t
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--loss", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    catalog = Catalog.load(a.data_root)
    manifest = catalog.path("shard_manifest", format="simplified")
    uri = tracking_uri(catalog.path("model_registry"))
    cfg = EvalConfig.from_dict(catalog.evaluate_defaults)
    refs, missing = run.resolve_models([16, 32, 64, 128], [a.loss], uri)
    if missing:
        sys.exit(f"no champion for {missing} in {uri}: train them first (README command 1)")
    per_model: dict[str, list[float]] = {r.family: [] for r in refs}
    publish, figures, total = [], [], []
    for _ in range(a.rounds):
        with tempfile.TemporaryDirectory() as tmp:
            t_all = time.perf_counter()
            parts = []
            for r in refs:
                t = time.perf_counter()
                parts.append(run.evaluate_part(r.model_uri, uri, manifest, cfg, Path(tmp) / r.family, log_to_run=False))
                per_model[r.family].append(time.perf_counter() - t)
            t = time.perf_counter()
            run.publish(parts, lambda n: Path(tmp) / "metrics" / f"{n}.parquet", lambda n: Path(tmp) / "fig" / f"{n}.png",
                        figures=False)
            publish.append(time.perf_counter() - t)
            total.append(time.perf_counter() - t_all)
            t = time.perf_counter()
            run.publish(parts, lambda n: Path(tmp) / "metrics" / f"{n}.parquet", lambda n: Path(tmp) / "fig" / f"{n}.png")
            figures.append(time.perf_counter() - t - publish[-1])
    print(f"\nISO 9283 evaluation, {a.loss} loss, {cfg.commands_per_task} commands/task, {cfg.pose_samples} pose + "
          f"{cfg.path_samples} path samples, conditions {list(cfg.conditions)} + {cfg.compare_split}; "
          f"{a.threads} threads, median of {a.rounds}")
    print(f"{'step':<42}{'seconds':>10}")
    for name, v in per_model.items():
        print(f"{'score ' + name:<42}{statistics.median(v):>10.2f}")
    print(f"{'the 7 tables (4 models)':<42}{statistics.median(publish):>10.2f}")
    print(f"{'whole Table 2, four models: scores + tables':<42}{statistics.median(total):>10.2f}   (target < 30 s)")
    print(f"{'figures (13 PNG), on top':<42}{statistics.median(figures):>10.2f}")
    print("\nstages of one model (latent 64, clean test split only):")
    for name, v in stages(f"models:/cvae-latent64{'' if a.loss == 'paper' else '-' + a.loss}@champion", uri, manifest,
                          cfg).items():
        print(f"  {name:<40}{v:>10.3f}")


if __name__ == "__main__":
    main()
