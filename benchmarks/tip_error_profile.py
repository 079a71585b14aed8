"""Where along the path a model's worst pen-tip errors fall: pen-up (transit) or pen-down steps.

    python benchmarks/tip_error_profile.py --weights DIR/model.safetensors --manifest PATH

On the test split's original drawings, the reconstruction from z = mu: the share of drawings
whose max-over-path tip error falls on a pen-up step (against the share of pen-up steps), the
mean error on pen-up and pen-down steps, the max over each kind of step, and the command's tip
speed per step overall and at the worst step, how far the worst step lies from a pen change
(the pen's descent onto the paper or rise off it), how broad the worst error is, and the max
error by the drawing's stroke count. Also, for the dataset itself: tip travel per
joint radian in transits and tip travel per step in the air and on the paper (the resampling's
``transit_metres_per_rad``, planning/resample.py). Numbers behind docs/experiments.md, points 5, 14 and 15.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    import h5py
    import torch

    from trajectory_lib.model.checkpoint import load_weights
    from trajectory_lib.model.torch_fk import TorchFK
    from trajectory_lib.sketches.canvas import is_augmented

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", type=Path, help="a trained model (omit for the dataset's numbers only)")
    p.add_argument("--manifest", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    xs, labels, pens = [], [], []
    for entry in json.loads(args.manifest.read_text())["shards"]:
        with h5py.File(args.manifest.parent / entry["file"], "r") as f:
            keep = [i for i, (k, s) in enumerate(zip(f["key_id"][:], f["split"][:]))
                    if s == 2 and not is_augmented(k.decode())]
            xs.append(f["joints"][:][keep])
            labels.append(f["label"][:][keep])
            pens.append(f["pen"][:][keep].astype(bool))
    x = torch.as_tensor(np.concatenate(xs))
    label = torch.as_tensor(np.concatenate(labels).astype(np.int64))
    down = np.concatenate(pens)
    fk = TorchFK()
    with torch.no_grad():
        q = fk.denormalise(x)
        tip = fk.tip_position(q).numpy()
    dq = np.linalg.norm(np.diff(q.numpy().astype(np.float64), axis=1), axis=2)
    dtip = np.linalg.norm(np.diff(tip, axis=1), axis=2)
    air, paper = ~down[:, 1:] & ~down[:, :-1], down[:, 1:] & down[:, :-1]
    print(f"{len(x)} test drawings; transits: {dtip[air].sum() / dq[air].sum():.3f} m of tip travel per joint radian")
    print(f"tip travel per step: {100 * dtip[air].mean():.2f} cm in the air, {100 * dtip[paper].mean():.2f} cm on "
          f"the paper; pen-up steps {100 * (~down).mean():.0f} %")
    if args.weights is None:
        return 0
    model, _ = load_weights(args.weights)
    with torch.no_grad():
        y = model.one_hot(label)
        mu, _ = model.encode(x, y)
        d = fk.tip_distances(model.decode(mu, y), x).numpy()
    worst = d.argmax(1)
    rows = np.arange(len(d))
    up = ~down
    print(f"max-over-path error {100 * d.max(1).mean():.2f} cm, mean {100 * d.mean():.2f} cm")
    print(f"worst step on a pen-up step: {100 * up[rows, worst].mean():.0f} % of drawings")
    print(f"mean error: pen-up {100 * d[up].mean():.2f} cm, pen-down {100 * d[~up].mean():.2f} cm; max over "
          f"pen-up steps {100 * np.where(up, d, 0).max(1).mean():.2f} cm, over pen-down "
          f"{100 * np.where(~up, d, 0).max(1).mean():.2f} cm")
    speed = np.concatenate([dtip, dtip[:, -1:]], axis=1)
    print(f"command tip speed: median {100 * np.median(speed):.2f} cm/step, at the worst step "
          f"{100 * np.median(speed[rows, worst]):.2f} cm/step")
    # steps from the worst step to the nearest pen change (0: the step before or after it)
    change = np.zeros_like(down)
    flips = down[:, 1:] != down[:, :-1]
    change[:, 1:] |= flips
    change[:, :-1] |= flips
    steps = np.arange(d.shape[1])
    away = np.array([np.abs(steps[w] - np.flatnonzero(c)).min() for w, c in zip(worst, change)])
    bins = {"0": (0, 1), "1-2": (1, 3), "3-5": (3, 6), "6+": (6, 1 << 30)}
    print("worst step's distance to a pen change (steps): " + ", ".join(
        f"{name}: {100 * ((away >= lo) & (away < hi)).mean():.0f} %" for name, (lo, hi) in bins.items()))
    print(f"mean error on pen-change steps {100 * d[change].mean():.2f} cm, elsewhere {100 * d[~change].mean():.2f} cm")
    wide = np.median((d > 0.7 * d.max(1, keepdims=True)).sum(1))
    print(f"steps within 70 % of a drawing's max error: median {wide:.0f}")
    strokes = (down[:, 1:] & ~down[:, :-1]).sum(1)
    parts = []
    for lo, hi in ((1, 3), (3, 6), (6, 10), (10, 1 << 30)):
        these = (strokes >= lo) & (strokes < hi)
        if these.any():
            name = f"{lo}+" if hi > 1000 else f"{lo}-{hi - 1}"
            parts.append(f"{name}: {100 * d.max(1)[these].mean():.2f} cm ({these.sum()} drawings)")
    print("max-over-path error by strokes: " + ", ".join(parts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
