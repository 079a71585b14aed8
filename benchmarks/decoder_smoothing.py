"""Does the prior draw its task once the decoder knows the space between codes? An experiment.

    python benchmarks/decoder_smoothing.py --manifest PATH --model-dir DIR --out DIR
        [--sigma-min 0.25] [--steps 1500] [--learning-rate 5e-4]

The fit recipe's posteriors are narrow (sigma ~0.02 against ~2 between neighbouring codes of a
task: docs/experiments.md point 18), so the decoder has learned small balls around the train
codes and any new code lands between them. Here the encoder (and the learned prior) stay frozen
and the decoder is fine-tuned on z = mu + max(sigma, sigma_min) eps with the clean drawing as its
target, on the recipe's own reconstruction terms (no KL: the encoder does not move), so that
the balls of neighbouring drawings of a task overlap. The result is saved like a training
(``model.safetensors`` + sidecar) for ``generation_experiments.py --model-dir`` and
``train_experiments.py --rescore``. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.checkpoint import load_weights, save_weights  # noqa: E402
from trajectory_lib.model.config import loss_from_dict  # noqa: E402
from trajectory_lib.model.data import ShardBatches  # noqa: E402
from trajectory_lib.model.losses import cvae_loss  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402


def finetune(model: torch.nn.Module, params: list, manifest: Path, batch_size: int, steps: int, learning_rate: float,
             data_seed: int, loss_of: Callable[[torch.Tensor, torch.Tensor], dict]) -> float:
    """``steps`` Adam steps (cosine-annealed) on ``params`` of ``model`` over the train split,
    ``loss_of(x, label)["total"]`` each batch; the model left in eval mode. Returns minutes."""
    opt = torch.optim.Adam(params, lr=learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    start, step = time.perf_counter(), 0
    model.train()
    with ShardBatches(manifest, "train", batch_size, preload=True) as data:
        epoch = 0
        while step < steps:
            for x, label in data.epoch(data_seed, epoch):
                if step >= steps:
                    break
                parts = loss_of(x, label)
                opt.zero_grad(set_to_none=True)
                parts["total"].backward()
                opt.step()
                sched.step()
                step += 1
                if step % 250 == 0:
                    print(f"step {step}/{steps}: total {float(parts['total'].detach()):.1f}, "
                          f"{time.perf_counter() - start:.0f} s", flush=True)
            epoch += 1
    model.eval()
    return round((time.perf_counter() - start) / 60, 2)


def sidecar(meta: dict) -> dict:
    """A fine-tuned model's sidecar: its source's, less what save_weights writes anew."""
    return {k: v for k, v in meta.items() if k not in ("format", "weights_sha256")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", type=Path, required=True)
    ap.add_argument("--model-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--sigma-min", type=float, default=0.25)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--learning-rate", type=float, default=5e-4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(2)
    (weights,) = sorted(args.model_dir.rglob("model.safetensors"))
    model, meta = load_weights(weights)
    loss_cfg = loss_from_dict(meta["loss_config"])
    from trajectory_lib.evaluation.commands import dataset_scene

    fk = TorchFK(PandaModel(tip_offset=dataset_scene(args.manifest)[1]))
    decoder = [p for n, p in model.named_parameters() if n.startswith(("decoder", "from_fit", "linear_W"))]
    for p in model.parameters():
        p.requires_grad_(False)
    for p in decoder:
        p.requires_grad_(True)
    gen = torch.Generator().manual_seed(args.seed)
    scale = model.loss_fit_scale()

    def loss_of(x: torch.Tensor, label: torch.Tensor) -> dict:
        y = model.one_hot(label)
        with torch.no_grad():
            mu, logvar = model.encode(x, y)
        sigma = torch.exp(0.5 * logvar).clamp_min(args.sigma_min)
        z = mu + sigma * torch.randn(mu.shape, generator=gen)
        return cvae_loss(loss_cfg, model.decode(z, y), x, mu, logvar, fk, kl_scale=0.0, fit_scale=scale,
                         prior=model.prior(y))

    minutes = finetune(model, decoder, args.manifest, 64, args.steps, args.learning_rate, args.seed, loss_of)
    side = sidecar(meta)
    side["decoder_smoothing"] = {"sigma_min": args.sigma_min, "steps": args.steps, "learning_rate": args.learning_rate,
                                 "from": str(weights), "minutes": minutes}
    out = args.out / f"smoothed_sigma{args.sigma_min:g}"
    out.mkdir(parents=True, exist_ok=True)
    save_weights(out, model.state_dict(), side)
    print(json.dumps(side["decoder_smoothing"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
