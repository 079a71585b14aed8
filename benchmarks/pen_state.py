"""How well a trained model's decoder keeps the pen state: the ink it misses and the ink it adds.

    python benchmarks/pen_state.py --data-root DIR [--model-uri models:/cvae-latent64-fit@champion]
        [--model-dir DIR ...] [--split val] [--per-task]

Each drawing of the split (originals, no augmented copies) is encoded and decoded from its
posterior mean; both trajectories go through FK. On the target's pen-down steps (tip within 5 mm
of its lowest tip, the surface of a horizontal canvas) the decoded tip counts as **missed ink**
when it floats above 12 mm (generation's repair then lifts the pen: the stroke is not drawn); on
its pen-up steps (25 mm or more over the surface) as **extra ink** when it sinks below 12 mm (the
repair puts the pen down: a transit is drawn). Also the mean tip error on the strokes and on the
transits (cm). A diagnostic for what the recogniser of generated drawings sees (issue 32,
docs/experiments.md point 19); the model's loss never sees it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.evaluation.recogniser import split_drawings  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402

PEN_DOWN_WITHIN, PEN_UP_FROM, REPAIR_THRESHOLD = 0.005, 0.025, 0.012  # m over the surface


def pen_state(model: torch.nn.Module, x: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    """Per drawing: missed (down steps floating), extra (up steps sunk), their counts, tip errors."""
    fk = TorchFK()
    out: dict[str, list] = {k: [] for k in ("missed", "down", "extra", "up", "stroke_err", "transit_err")}
    with torch.no_grad():
        for i in range(0, len(x), 256):
            xt = torch.as_tensor(x[i:i + 256])
            yy = model.one_hot(torch.as_tensor(y[i:i + 256]))
            d, h, h_hat = fk.tip_distances_and_heights(model.decode(model.encode(xt, yy)[0], yy), xt)
            surface = h.amin(dim=1, keepdim=True)
            down, up = h <= surface + PEN_DOWN_WITHIN, h >= surface + PEN_UP_FROM
            out["missed"].append((down & (h_hat - surface > REPAIR_THRESHOLD)).sum(1))
            out["extra"].append((up & (h_hat - surface < REPAIR_THRESHOLD)).sum(1))
            out["down"].append(down.sum(1))
            out["up"].append(up.sum(1))
            out["stroke_err"].append((d * down).sum(1) / down.sum(1))
            out["transit_err"].append((d * ~down).sum(1) / (~down).sum(1).clamp_min(1))
    return {k: torch.cat(v).numpy() for k, v in out.items()}


def summary(s: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, float]:
    return {"missed_ink": s["missed"][sel].sum() / max(s["down"][sel].sum(), 1),
            "extra_ink": s["extra"][sel].sum() / max(s["up"][sel].sum(), 1),
            "stroke_err_cm": 100 * float(s["stroke_err"][sel].mean()),
            "transit_err_cm": 100 * float(s["transit_err"][sel].mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--model-uri", help="a registered model (default: cvae-latent64-fit@champion unless --model-dir)")
    ap.add_argument("--model-dir", type=Path, action="append", default=[],
                    help="a train_experiments.py --save folder (repeatable), besides --model-uri")
    ap.add_argument("--split", default="val", choices=("train", "val", "test"))
    ap.add_argument("--per-task", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(2)
    from trajectory_lib.model.checkpoint import load_weights
    from trajectory_lib.model.registry import load_model, tracking_uri

    catalog = Catalog.load(args.data_root)
    manifest = catalog.path("shard_manifest", format="simplified")
    tasks = json.loads(Path(manifest).read_text())["tasks"]
    x, y, _ = split_drawings(manifest, args.split, originals_only=True)
    uri = args.model_uri or (None if args.model_dir else "models:/cvae-latent64-fit@champion")
    models = [(uri, load_model(uri, tracking_uri(catalog.path("model_registry")), manifest_path=manifest)[0])] if uri else []
    for d in args.model_dir:
        found = sorted(d.rglob("model.safetensors"))
        if len(found) != 1:
            raise SystemExit(f"{d}: expected one model.safetensors, found {len(found)}")
        models.append((str(d), load_weights(found[0])[0]))
    print(f"{len(x)} {args.split} drawings (originals) of {len(tasks)} tasks\n")
    print(f"{'model':<48}{'task':<10}{'missed ink':>11}{'extra ink':>10}{'stroke cm':>10}{'transit cm':>11}")
    for name, model in models:
        s = pen_state(model.eval(), x, y)
        for task, sel in [("all", np.ones(len(y), bool))] + ([(t, y == k) for k, t in enumerate(tasks)]
                                                              if args.per_task else []):
            r = summary(s, sel)
            print(f"{name[-47:]:<48}{task:<10}{r['missed_ink']:>11.1%}{r['extra_ink']:>10.1%}"
                  f"{r['stroke_err_cm']:>10.2f}{r['transit_err_cm']:>11.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
