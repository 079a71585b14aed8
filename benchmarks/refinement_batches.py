"""How large a batch the evaluation's refinement should run in: time per batch size, and that the codes do not change.

    python benchmarks/refinement_batches.py --model-dir DIR [--steps 30] [--rounds 3]

The evaluation refines the posterior mean of every command of every condition it scores (the
test split's clean, noisy and noise-sweep commands and the train split's: 10 x 80 on the
default settings; model/inference.py). Each refinement step is a decode, the loss and its
gradient: ~1,000 small ops, so on 2 cores a batch of 64 leaves the second thread idle much of
the time. This times 14 x 80 commands (for a saved model, with noise at the sweep's levels)
refined per condition in batches of 64 + 16 (the evaluation before Sampler.refine_ahead), and all
together in batches of N, interleaved over rounds (medians), and checks that every batch size
gives the per-condition codes exactly. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.checkpoint import load_weights  # noqa: E402
from trajectory_lib.model.config import loss_from_dict  # noqa: E402
from trajectory_lib.model.inference import Refinement, refine_posterior  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model-dir", type=Path, required=True, help="a folder with model.safetensors (a CVAE)")
    ap.add_argument("--steps", type=int, default=30, help="refinement steps (the evaluation's: 100; time is linear in them)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batches", default="80,160,280,560,1120")
    args = ap.parse_args()
    torch.set_num_threads(2)
    (weights,) = sorted(args.model_dir.rglob("model.safetensors"))
    model, meta = load_weights(weights)
    loss, fk, refinement = loss_from_dict(meta["loss_config"]), TorchFK(), Refinement(args.steps, 0.05)
    g = torch.Generator().manual_seed(0)
    base = 0.5 + 0.03 * torch.randn(80, 512, 7, generator=g)
    levels = [0.0] + [1e-4, 1e-3, 3e-3, 1e-2] * 3 + [0.0]  # clean, the sweep twice over, train's clean
    x = torch.cat([base + s ** 0.5 * torch.randn(80, 512, 7, generator=g) for s in levels])
    y = model.one_hot(torch.randint(0, 8, (80,), generator=g).repeat(len(levels)))

    def per_condition() -> torch.Tensor:
        return torch.cat([refine_posterior(model, xc[i:i + 64], yc[i:i + 64], loss, refinement, fk=fk)[0]
                          for xc, yc in zip(x.split(80), y.split(80)) for i in range(0, 80, 64)])

    def together(b: int) -> torch.Tensor:
        return torch.cat([refine_posterior(model, x[i:i + b], y[i:i + b], loss, refinement, fk=fk)[0]
                          for i in range(0, len(x), b)])

    runs = {"per condition, 64 + 16": per_condition, **{f"all together, {b}": (lambda b=int(b): together(b))
                                                        for b in args.batches.split(",")}}
    times: dict[str, list[float]] = {k: [] for k in runs}
    reference = per_condition()
    equal = {}
    for _ in range(args.rounds):
        for name, fn in runs.items():
            t = time.perf_counter()
            mu = fn()
            times[name].append(time.perf_counter() - t)
            equal[name] = bool(torch.equal(mu, reference))
    base_s = statistics.median(times["per condition, 64 + 16"])
    print(f"{len(x)} commands, {args.steps} steps, {args.rounds} rounds, 2 threads")
    print("| batches | median s | vs per condition | codes equal |\n|---|---|---|---|")
    for name, t in times.items():
        m = statistics.median(t)
        print(f"| {name} | {m:.2f} | {base_s / m:.2f} x | {'yes' if equal[name] else 'NO'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
