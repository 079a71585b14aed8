"""Does the encoder find better codes when it sees the decoder's redraw of its guess? An experiment.

    python benchmarks/encoder_feedback.py --manifest PATH --model-dir DIR --out DIR
        [--steps 1000] [--learning-rate 1e-3] [--input-noise 0.5] [--bf16]

``model.encoder_feedback`` (model/cvae.py) adds a second network that reads the command and the
error of the decoder's redraw of the encoder's mean, decode(mu0) - x, and corrects the mean once
(iterative amortized inference with the error as input, Marino et al. 2018). Here it is trained
alone on a trained model: the encoder, its variance, the decoder and the prior stay frozen, and
the correction trains on the recipe's own loss at its final KL scale, through the frozen decoder,
on the training split with the recipe's denoising corruption (the target stays the clean path).
The result is saved like a training (``model.safetensors`` + sidecar, ``encoder_feedback`` true)
for ``train_experiments.py --rescore``. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.checkpoint import load_weights, save_weights  # noqa: E402
from trajectory_lib.model.config import TrainConfig, loss_from_dict  # noqa: E402
from trajectory_lib.model.cvae import CVAE  # noqa: E402
from trajectory_lib.model.losses import cvae_loss  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402
from trajectory_lib.model.training import corrupt  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402
from benchmarks.decoder_smoothing import finetune, sidecar  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", type=Path, required=True)
    ap.add_argument("--model-dir", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--learning-rate", type=float, default=1e-3)
    ap.add_argument("--input-noise", type=float, default=None, help="fraction of corrupted inputs (default: the recipe's)")
    ap.add_argument("--bf16", action="store_true", help="the forward under a bfloat16 autocast (loop.precision)")
    ap.add_argument("--jitter", type=float, default=0.0,
                    help="train-time N(0, jitter^2) added to the encoder's mean before the redraw: errors as large as test's")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(2)
    (weights,) = sorted(args.model_dir.rglob("model.safetensors"))
    base, meta = load_weights(weights)
    model = CVAE(replace(base.cfg, encoder_feedback=True))
    missing, unexpected = model.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("feedback.") for k in missing), (missing, unexpected)
    loss_cfg = loss_from_dict(meta["loss_config"])
    known = TrainConfig.__dataclass_fields__
    train_cfg = TrainConfig(**{k: v for k, v in meta["train_config"].items() if k in known})
    if args.input_noise is not None:
        train_cfg = replace(train_cfg, input_noise=args.input_noise)
    from trajectory_lib.evaluation.commands import dataset_scene

    fk = TorchFK(PandaModel(tip_offset=dataset_scene(args.manifest)[1]))
    model.feedback_jitter = args.jitter
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("feedback."))
    params = [p for p in model.parameters() if p.requires_grad]
    gen = torch.Generator().manual_seed(args.seed)
    scale = model.loss_fit_scale()

    def loss_of(x: torch.Tensor, label: torch.Tensor) -> dict:
        x_in = corrupt(x, train_cfg, gen) if train_cfg.input_noise > 0 else x
        y = model.one_hot(label)
        ctx = torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()
        with ctx:
            noise = model.input_noise(x_in)
            mu, logvar = model.encode(x_in, y, noise)
            z = mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
            x_hat = model.decode(z, y, noise)  # the target stays the clean x
        return cvae_loss(loss_cfg, x_hat.float(), x, mu.float(), logvar.float(), fk, kl_scale=1.0,
                         fit_scale=scale, prior=model.prior(y))

    minutes = finetune(model, params, args.manifest, train_cfg.batch_size, args.steps, args.learning_rate,
                       args.seed + 1000, loss_of)
    out = args.out / f"feedback{args.steps}_lr{args.learning_rate:g}_j{args.jitter:g}"
    side = sidecar(meta)
    side["model_config"] = {**meta["model_config"], "encoder_feedback": True}
    side["encoder_feedback"] = {"steps": args.steps, "learning_rate": args.learning_rate,
                                "input_noise": train_cfg.input_noise, "bf16": args.bf16, "jitter": args.jitter,
                                "from": str(weights), "minutes": minutes}
    out.mkdir(parents=True, exist_ok=True)
    save_weights(out, model.state_dict(), side)
    print(json.dumps(side["encoder_feedback"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
