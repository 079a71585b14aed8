"""Close the amortization gap in the encoder itself: fine-tune it with the decoder frozen. An experiment.

    python benchmarks/encoder_finetune.py --manifest PATH --model-dir DIR --out DIR
        [--steps 1000] [--learning-rate 5e-4] [--input-noise 0.5] [--no-kl] [--mean-code]
        [--sleep code|output [--sleep-only]] [--reinit-encoder --seed N] [--target refined]

Refining each drawing's code by gradient descent on the decoder (model/inference.py) gains
0.5-0.7 cm of Table 2 over the encoder's own code (docs/experiments.md points 16-17): a better
code exists for the frozen decoder, and the encoder does not find it (Cremer et al. 2018, the
amortization gap). Here the decoder (and the learned prior) stay frozen and the encoder, with
its mean and variance heads, trains on the recipe's own loss at its final KL scale, through
the frozen decoder, on the training split with the recipe's denoising corruption (the
decoder's target stays the clean path). The result is saved like a training
(``model.safetensors`` + sidecar) for ``train_experiments.py --rescore``. Run it alone on the
machine. The variants: a sleep phase (the encoder reads the decoder's drawing of a jittered train
code and gives the code back), a fresh encoder (new weights: an ensemble member), and regression
onto the refined codes instead of the loss. None moved val by more than 0.03 cm on the main job
(docs/experiments.md points 20 and 28).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.checkpoint import load_weights, save_weights  # noqa: E402
from trajectory_lib.model.config import TrainConfig, loss_from_dict  # noqa: E402
from trajectory_lib.model.losses import cvae_loss  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402
from trajectory_lib.model.training import corrupt  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402
from benchmarks.decoder_smoothing import finetune, sidecar  # noqa: E402

ENCODER = ("encoder", "encoder_dense", "mu", "logvar")  # CVAE parameter prefixes of q(z | x, y)


def distil_refined(model, params: list, args: argparse.Namespace, train_cfg: TrainConfig, loss_cfg, fk: TorchFK,
                   gen: torch.Generator) -> float:
    """Refine the codes of ``args.distil_rows`` train rows (a seeded shuffle, copies included)
    with the frozen model, then ``args.steps`` Adam steps (cosine) regressing the encoder's mean of
    each row, corrupted as in training, onto its refined code. Returns minutes, refinement included."""
    import time

    from trajectory_lib.model.data import ShardBatches
    from trajectory_lib.model.inference import Refinement, refine_posterior

    start = time.perf_counter()
    xs, labels, codes = [], [], []
    model.eval()
    with ShardBatches(args.manifest, "train", 256, preload=True) as data:
        # shuffled: the shards hold their rows sorted by task, so file order's first rows are a few tasks
        for x, label in data.epoch(args.seed, 0, shuffle=True):
            if sum(len(b) for b in xs) >= args.distil_rows:
                break
            mu, _ = refine_posterior(model, x, model.one_hot(label), loss_cfg, Refinement(), fk=fk)
            xs.append(x), labels.append(label), codes.append(mu)
    x_all, label_all, z_all = torch.cat(xs), torch.cat(labels), torch.cat(codes)
    print(f"refined {len(x_all)} train codes in {time.perf_counter() - start:.0f} s, per task "
          f"{torch.bincount(label_all).tolist()}", flush=True)
    opt = torch.optim.Adam(params, lr=args.learning_rate)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps)
    model.train()
    for step in range(1, args.steps + 1):
        rows = torch.randint(len(x_all), (train_cfg.batch_size,), generator=gen)
        x = x_all[rows]
        x_in = corrupt(x, train_cfg, gen) if train_cfg.input_noise > 0 else x
        mu, _ = model.encode(x_in, model.one_hot(label_all[rows]))
        loss = ((mu - z_all[rows]) ** 2).sum(dim=1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0:
            print(f"step {step}/{args.steps}: code error {float(loss.detach()):.2f}, "
                  f"{time.perf_counter() - start:.0f} s", flush=True)
    model.eval()
    return round((time.perf_counter() - start) / 60, 2)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", type=Path, required=True)
    ap.add_argument("--model-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--learning-rate", type=float, default=5e-4)
    ap.add_argument("--input-noise", type=float, default=None, help="fraction of corrupted inputs (default: the recipe's)")
    ap.add_argument("--no-kl", action="store_true", help="reconstruction terms only (the codes may sharpen)")
    ap.add_argument("--mean-code", action="store_true",
                    help="decode the posterior mean, not a sample: the refinement's own objective, amortized")
    ap.add_argument("--sleep", choices=("off", "code", "output"), default="off",
                    help="add a sleep phase (wake-sleep, Hinton et al. 1995): the encoder also reads the decoder's "
                         "drawing of a jittered train code and learns to give that code back (code: squared error "
                         "in code units; output: the recipe's reconstruction terms through the frozen decoder)")
    ap.add_argument("--sleep-only", action="store_true", help="the sleep phase alone, no wake loss")
    ap.add_argument("--sleep-weight", type=float, default=1.0)
    ap.add_argument("--dream-radius", type=float, default=0.5,
                    help="standard deviation per unit of the jitter added to the encoder's train code (code units)")
    ap.add_argument("--target", choices=("loss", "refined"), default="loss",
                    help="loss: the recipe's loss through the frozen decoder; refined: regress the encoder's mean "
                         "(on noisy and clean inputs) onto the refined codes of --distil-rows train rows "
                         "(model/inference.py, the issue's 'toward the refined codes')")
    ap.add_argument("--distil-rows", type=int, default=4096, help="train rows refined for --target refined")
    ap.add_argument("--reinit-encoder", action="store_true",
                    help="start the encoder from fresh weights (seeded by --seed): an ensemble member for the frozen decoder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--moving-dreams", action="store_true",
                    help="dream from the encoder being trained, not a frozen copy of the one loaded")
    args = ap.parse_args()
    if args.sleep_only and args.sleep == "off":
        ap.error("--sleep-only needs --sleep code or output")
    if args.target == "refined" and (args.sleep != "off" or args.mean_code or args.no_kl):
        ap.error("--target refined regresses codes: --sleep, --mean-code and --no-kl do not apply")
    torch.set_num_threads(2)
    if not args.manifest.is_file():
        ap.error(f"--manifest {args.manifest}: no such file (a dataset's manifest.json)")
    found = sorted(args.model_dir.rglob("model.safetensors"))
    if len(found) != 1:
        ap.error(f"--model-dir {args.model_dir}: holds {len(found)} model.safetensors, not one")
    (weights,) = found
    model, meta = load_weights(weights)
    loss_cfg = loss_from_dict(meta["loss_config"])
    known = TrainConfig.__dataclass_fields__
    train_cfg = TrainConfig(**{k: v for k, v in meta["train_config"].items() if k in known})
    if args.input_noise is not None:
        train_cfg = replace(train_cfg, input_noise=args.input_noise)
    from trajectory_lib.evaluation.commands import dataset_scene

    fk = TorchFK(PandaModel(tip_offset=dataset_scene(args.manifest)[1]))
    loaded_copy = copy.deepcopy(model).eval()
    if args.reinit_encoder:
        if model.cfg.residual == "pca" or model.cfg.denoising_encoder_above:
            ap.error("--reinit-encoder: a pca residual's zeroed head or a second encoder is not rebuilt here")
        torch.manual_seed(args.seed)
        model.encoder, model.encoder_dense, model.mu, model.logvar = model._encoder_nets()
        model.encoder.to(memory_format=torch.channels_last)
    for name, p in model.named_parameters():
        p.requires_grad_(name.split(".")[0] in ENCODER)
    params = [p for p in model.parameters() if p.requires_grad]
    gen = torch.Generator().manual_seed(args.seed)
    scale = model.loss_fit_scale()

    def wake(x: torch.Tensor, y: torch.Tensor) -> dict:
        x_in = corrupt(x, train_cfg, gen) if train_cfg.input_noise > 0 else x
        noise = model.input_noise(x_in)  # what a noise-conditional decoder reads, as in training
        mu, logvar = model.encode(x_in, y)
        z = mu if args.mean_code else mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
        x_hat = model.decode(z, y, noise)  # the target stays the clean x
        return cvae_loss(loss_cfg, x_hat, x, mu, logvar, fk, kl_scale=0.0 if args.no_kl else 1.0,
                         fit_scale=scale, prior=model.prior(y))

    # dreams start from the encoder as loaded (a fixed distribution), or follow the one training
    source = model if args.moving_dreams else loaded_copy

    def sleep(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The encoder on a dreamed drawing: the decoder's drawing of a code near a train code,
        a new input whose best code is known (the sleep phase of wake-sleep)."""
        with torch.no_grad():
            z_dream = source.encode(x, y)[0]
            z_dream = z_dream + args.dream_radius * torch.randn(z_dream.shape, generator=gen)
            x_dream = model.decode(z_dream, y)
        mu, logvar = model.encode(x_dream, y)
        if args.sleep == "code":
            return ((mu - z_dream) ** 2).sum(dim=1).mean()
        return cvae_loss(loss_cfg, model.decode(mu, y), x_dream, mu, logvar, fk, kl_scale=0.0,
                         fit_scale=scale, prior=model.prior(y))["total"]

    def loss_of(x: torch.Tensor, label: torch.Tensor) -> dict:
        y = model.one_hot(label)
        parts = {"total": torch.zeros(())} if args.sleep_only else wake(x, y)
        if args.sleep != "off":
            parts = {**parts, "total": parts["total"] + args.sleep_weight * sleep(x, y)}
        return parts

    if args.target == "refined":
        minutes = distil_refined(model, params, args, train_cfg, loss_cfg, fk, gen)
    else:
        minutes = finetune(model, params, args.manifest, train_cfg.batch_size, args.steps, args.learning_rate,
                           args.seed + 1000, loss_of)
    tag = f"_refined{args.distil_rows}" if args.target == "refined" else ""
    tag += "" if args.sleep == "off" else (f"_sleep-{args.sleep}{'-only' if args.sleep_only else ''}"
                                           f"{'-moving' if args.moving_dreams else ''}_r{args.dream_radius:g}_w{args.sleep_weight:g}")
    out = args.out / f"encoder_ft{args.steps}{'_mean' if args.mean_code else ''}_lr{args.learning_rate:g}{tag}"
    if args.reinit_encoder:
        out = out.with_name(out.name + f"_reinit_seed{args.seed}")
    side = sidecar(meta)
    side["encoder_finetune"] = {"steps": args.steps, "learning_rate": args.learning_rate,
                                "input_noise": train_cfg.input_noise, "kl": not args.no_kl,
                                "mean_code": args.mean_code, "from": str(weights),
                                "sleep": args.sleep, "sleep_only": args.sleep_only, "moving_dreams": args.moving_dreams,
                                "sleep_weight": args.sleep_weight, "dream_radius": args.dream_radius,
                                "reinit_encoder": args.reinit_encoder, "target": args.target,
                                "distil_rows": args.distil_rows if args.target == "refined" else None, "seed": args.seed,
                                "minutes": minutes}
    out.mkdir(parents=True, exist_ok=True)
    save_weights(out, model.state_dict(), side)
    print(json.dumps(side["encoder_finetune"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
