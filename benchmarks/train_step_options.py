"""Training-step options on this CPU: batch size, torch.compile, threads, bfloat16, fused AdamW.

    python benchmarks/train_step_options.py [--batches 32,64,128,256] [--compile 64,128]
                                            [--threads 1,2] [--bf16 64] [--fused 64]
                                            [--steps 20] [--rounds 3]

One process builds the default recipe's network and loss (catalog ``train.recipes.fit`` at
latent 64: dataset-standardised joints, linear head, learned prior, KL with free bits, the
smooth-max pen-tip term through torch_fk.py) and times whole training steps (forward, loss,
backward, clipping, AdamW) on in-memory batches shaped like the shards' (512 x 7). Every
variant runs ``--steps`` steps per round and the variants take turns for ``--rounds`` rounds,
so machine load hits them alike; separate processes on this shared 2-core machine differed by
up to 40 % for the same variant, more than the effects measured here. ``torch.compile``
(inductor) compiles the step per batch size once, before the rounds; its compile time is printed.
``--bf16`` times the step as ``loop.precision: bfloat16`` runs it (the forward under a bfloat16
autocast, the loss in float32: training.py), with fused AdamW as ``loop.fused_optimizer``;
``--fused`` the float32 step with fused AdamW alone.

Prints samples/s (the batch over the median step time) and the ratio to eager batch 64 at the
largest thread count, the loop's default.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.config import TrainSection  # noqa: E402
from trajectory_lib.model.cvae import CVAE  # noqa: E402
from trajectory_lib.model.losses import cvae_loss  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402


def make_step(batch: int, compiled: bool, bf16: bool = False, fused: bool = False
              ) -> tuple[Callable[[], None], float]:
    """A training step of the fit recipe on a fixed batch; (step, seconds spent compiling)."""
    section = TrainSection.from_dict(yaml.safe_load((ROOT / "data_catalog.yaml").read_text())["train"],
                                     recipe="fit", latent=64)
    torch.manual_seed(0)
    model = CVAE(replace(section.model, n_tasks=8))
    # the drawings' scale: joints near 0.5 of their range, per-joint spread ~0.03 (docs/model.md)
    model.fit_statistics(np.full(7, 0.5), np.full(7, 0.03), np.full((8, 512, 7), 0.5))
    opt = torch.optim.AdamW(model.parameters(), lr=section.loop.learning_rate,
                            weight_decay=section.loop.weight_decay, fused=fused or None)
    fk = TorchFK()
    x = 0.5 + 0.03 * torch.randn(batch, 512, 7)
    label = torch.randint(0, 8, (batch,))

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            x_hat, mu, logvar = model(x, label)
        parts = cvae_loss(section.loss, x_hat.float(), x, mu, logvar, fk, fit_scale=model.fit_scale,
                          prior=model.prior(model.one_hot(label)))
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), section.loop.grad_clip)
        opt.step()

    if not compiled:
        step()
        return step, 0.0
    fast = torch.compile(step)
    t0 = time.perf_counter()
    fast()
    fast()
    return fast, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="32,64,128,256")
    ap.add_argument("--compile", default="64,128", help="batch sizes also timed under torch.compile ('' = none)")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--bf16", default="64", help="batch sizes also timed in bfloat16 with fused AdamW ('' = none)")
    ap.add_argument("--fused", default="64", help="batch sizes also timed in float32 with fused AdamW ('' = none)")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    ints = lambda s: [int(v) for v in s.split(",") if v]  # noqa: E731
    threads = ints(args.threads)
    variants: dict[tuple[str, int, int], Callable[[], None]] = {}
    compile_s: dict[int, float] = {}
    torch.set_num_threads(max(threads))
    for b in ints(args.batches):
        variants[("eager", b, max(threads))] = make_step(b, False)[0]
    for b in ints(args.compile):
        variants[("compile", b, max(threads))], compile_s[b] = make_step(b, True)
    for b in ints(args.bf16):
        variants[("bf16+fused", b, max(threads))] = make_step(b, False, bf16=True, fused=True)[0]
    for b in ints(args.fused):
        variants[("fused", b, max(threads))] = make_step(b, False, fused=True)[0]
    # fewer threads: the same batch-64 step (one model), timed under another thread count
    step64 = variants.get(("eager", 64, max(threads))) or make_step(64, False)[0]
    variants.update({("eager", 64, t): step64 for t in threads if t != max(threads)})
    times: dict[tuple[str, int, int], list[float]] = {k: [] for k in variants}
    for _ in range(args.rounds):
        for key, step in variants.items():
            torch.set_num_threads(key[2])
            for _ in range(args.steps):
                t0 = time.perf_counter()
                step()
                times[key].append(time.perf_counter() - t0)
    print(f"torch {torch.__version__}; fit recipe, latent 64; medians of {args.rounds} x {args.steps} steps, interleaved")
    base = ("eager", 64, max(threads))
    base_rate = 64 / statistics.median(times[base])
    print(f"{'mode':<10} {'batch':>5} {'threads':>7} {'ms/step':>8} {'samples/s':>10} {'vs eager 64':>11} {'compile s':>9}")
    for key in sorted(times, key=lambda k: (k[2], k[0], k[1])):
        mode, b, t = key
        med = statistics.median(times[key])
        rate = b / med
        c = f"{compile_s[b]:.0f}" if mode == "compile" else ""
        print(f"{mode:<10} {b:>5} {t:>7} {1000 * med:>8.1f} {rate:>10.0f} {rate / base_rate:>10.2f}x {c:>9}")


if __name__ == "__main__":
    main()
