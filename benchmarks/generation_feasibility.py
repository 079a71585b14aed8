"""Feasibility of what a trained model generates, per task and source, as decoded and repaired.

    python benchmarks/generation_feasibility.py --weights DIR/model.safetensors --manifest PATH
        [--n 8] [--sources test,prior,aggregate] [--compliance 2,8] [--out DIR]

The feasibility study of ``flow run generate --all-tasks`` (generation/study.py) on a weights
file, without a registry: for each task, ``n`` drawings from each source, checked as decoded
and after repair at each pen compliance (the catalog's generate settings otherwise). Prints the
rate per task and source, the median TOPP-RA duration and the wall time, as a table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import json

    import torch

    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.evaluation.commands import dataset_scene
    from trajectory_lib.generation.config import GenerateConfig
    from trajectory_lib.generation.study import SOURCES, StudySettings, rate_table, run_study
    from trajectory_lib.model.checkpoint import load_weights
    from trajectory_lib.robot.panda import PandaModel
    from trajectory_lib.sketches.canvas import world_T_canvas

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--n", type=int, default=8)
    p.add_argument("--sources", default=",".join(SOURCES))
    p.add_argument("--compliance", default="2,8")
    p.add_argument("--out", type=Path, help="keep the study's files here (default: a temporary folder)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, meta = load_weights(args.weights)
    manifest = json.loads(args.manifest.read_text())
    scene, tip_offset = dataset_scene(args.manifest)
    cfg = GenerateConfig.from_dict(Catalog.load(None).generate_defaults)
    settings = StudySettings(n_per_task=args.n, sources=tuple(args.sources.split(",")),
                             compliance_mm=tuple(float(c) for c in args.compliance.split(",")))
    info = {"model": args.weights.parent.name, "run_id": "", "latent": meta["model_config"]["latent"],
            "recipe": meta.get("recipe")}
    out = args.out or Path(tempfile.mkdtemp(prefix="feasibility-"))
    t0 = time.perf_counter()
    result = run_study(model, info, list(meta["tasks"]), args.manifest, PandaModel(tip_offset=tip_offset), scene,
                       world_T_canvas(scene.canvas), manifest["dataset_version"], cfg, settings, out)
    wall = time.perf_counter() - t0
    table = rate_table(result["rows"])
    print(markdown(table))
    overall = table.drop(columns=["task", "median s", "repair mm"]).groupby("source", sort=False).mean().reset_index()
    print("\nmean over tasks:\n" + markdown(overall))
    print(f"\n{args.weights.parent.name} ({meta.get('recipe')}), {len(meta['tasks'])} tasks x {args.n} per source, "
          f"{wall:.1f} s; figures in {out}")
    return 0


def markdown(df) -> str:
    """A pandas frame as a markdown table (rates as %, other numbers to 1 decimal)."""
    cols = list(df.columns)
    fmt = lambda c, v: (f"{v:.0%}" if c not in ("median s", "repair mm") else f"{v:.1f}") if isinstance(v, float) else str(v)  # noqa: E731
    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(c, v) for c, v in zip(cols, row)) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
