"""Do encoders of one decoder make the same errors? An experiment (docs/experiments.md point 28).

    python benchmarks/encoder_agreement.py --manifest PATH --split val MODEL_DIR [MODEL_DIR ...]

The models share one decoder (the first one's; the others are ``encoder_finetune.py`` outputs of
it, e.g. ``--reinit-encoder``). For the split's original drawings (no augmented copies) it prints
the z = mu pen-tip error of each encoder's code decoded by the first model (cm, mean over the
path, mean over drawings), the same for the mean of the codes (an ensemble of encoders), and the
codes' spread between encoders (rms distance from their mean, per drawing, code units). Shared
errors (the mean no better than its members) mean an ensemble would not help: bias, not variance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.train_experiments import split_originals  # noqa: E402
from trajectory_lib.dataset.shards import SPLITS  # noqa: E402
from trajectory_lib.model.checkpoint import load_weights  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--manifest", type=Path, required=True)
    ap.add_argument("--split", default="val", choices=SPLITS)
    ap.add_argument("model_dirs", type=Path, nargs="+")
    args = ap.parse_args()
    torch.set_num_threads(2)
    if not args.manifest.is_file():
        ap.error(f"--manifest {args.manifest}: no such file (a dataset's manifest.json)")
    weights = [sorted(d.rglob("model.safetensors")) for d in args.model_dirs]
    for d, found in zip(args.model_dirs, weights):
        if len(found) != 1:
            ap.error(f"{d}: holds {len(found)} model.safetensors, not one")
    models = [load_weights(found[0])[0] for found in weights]
    xs, labels = zip(*split_originals(args.manifest, args.split))
    x, label = torch.as_tensor(np.concatenate(xs)), torch.as_tensor(np.concatenate(labels).astype(np.int64))
    decoder, fk = models[0], TorchFK()
    with torch.no_grad():
        y, noise = decoder.one_hot(label), decoder.input_noise(x)
        codes = torch.stack([m.encode(x, y)[0] for m in models])

        def tip_cm(mu: torch.Tensor) -> float:
            return 100 * float(fk.tip_distances(decoder.decode(mu, y, noise), x).mean())

        print(f"{args.split}: {len(x)} original drawings; z = mu tip error, cm (mean over the path)")
        print("| encoder | tip error cm |\n|---|---|")
        for d, mu in zip(args.model_dirs, codes):
            print(f"| {d.name} | {tip_cm(mu):.3f} |")
        print(f"| the mean of the {len(codes)} codes | {tip_cm(codes.mean(0)):.3f} |")
        spread = (codes - codes.mean(0)).pow(2).sum(2).mean(0).sqrt().mean()
        print(f"codes' spread between encoders: {float(spread):.2f} code units rms per drawing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
