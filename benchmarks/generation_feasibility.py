"""Feasibility of what a trained model generates from test posteriors, per task (no repair).

    python benchmarks/generation_feasibility.py --weights DIR/model.safetensors --manifest PATH [--n 8]

For each task, ``n`` drawings from the posteriors of its test command paths (z ~ q(z | x, y)),
decoded, de-normalised and checked by the feasibility rules of ``flow run generate``
(simulation/feasibility.py, the catalog's generate.feasibility settings). Prints the rate per
task and the reasons, as a table.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import torch

    from trajectory_lib.core.catalog import Catalog
    from trajectory_lib.evaluation.commands import dataset_scene
    from trajectory_lib.generation.config import GenerateConfig
    from trajectory_lib.generation.generate import generate_trajectories
    from trajectory_lib.model.checkpoint import load_weights
    from trajectory_lib.robot.panda import PandaModel
    from trajectory_lib.simulation.feasibility import feasibility_session

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", type=Path, required=True)
    p.add_argument("--manifest", type=Path, required=True)
    p.add_argument("--n", type=int, default=8)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, meta = load_weights(args.weights)
    tasks = json.loads(args.manifest.read_text())["tasks"]
    scene, tip_offset = dataset_scene(args.manifest)
    cfg = GenerateConfig.from_dict(Catalog.load(None).generate_defaults)
    total, ok = 0, 0
    print("| task | feasible | reasons |\n|---|---|---|")
    with feasibility_session(PandaModel(tip_offset=tip_offset), scene, cfg.feasibility) as checker:
        for task in tasks:
            g = generate_trajectories(model, tasks, task, args.n, seed=0, from_test=args.n, manifest_path=args.manifest)
            verdicts = [checker.check(q) for q in g.joints]
            good = sum(v.valid for v in verdicts)
            reasons = Counter(v.reason for v in verdicts if not v.valid)
            print(f"| {task} | {good}/{len(verdicts)} | {', '.join(f'{r} {c}' for r, c in reasons.most_common())} |")
            total, ok = total + len(verdicts), ok + good
    print(f"\n{ok}/{total} feasible ({100 * ok / total:.0f} %), model {args.weights.parent.name} ({meta.get('recipe')})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
