"""Training recipes side by side: train each on one dataset, score it the paper's way, print a table.

    python benchmarks/train_experiments.py --manifest PATH --recipes paper,fit [--latent 64]
        [--max-steps 1500] [--epochs 400] [--set fit:model.channels=[32,64,128,256] ...]
        [--pca] [--log benchmarks/results/train_experiments.jsonl] [--label NAME]

For each recipe (catalog ``train.recipes``; ``--set RECIPE:section.key=JSON`` adds overrides,
so a variant needs no catalog edit) the library's ``train()`` runs on the manifest with the
given step budget (``max_steps``; the recipe's early stopping may end it sooner), then:

- val MAE per element (shards' units), KL and active units at the best epoch (the loop's own
  validation), and the steps, wall time and samples/s of the training;
- mu-decode pen-tip error on the test split: max over the path and mean over the path, each
  averaged over the test trajectories (cm);
- Table 2 path accuracy / repeatability (cm, time-step pairing, clean input) on the test and
  train command paths (evaluation/study.py with the catalog's evaluate settings: 10 commands
  per task, 10 posterior samples each): the numbers the main job reports; and the accuracy on
  the val and test command paths under the paper's Gaussian (variance 0.01) and uniform (peak
  0.01) noise (``*_gauss``, ``*_unif``; val chooses, test reports);
- with the catalog's ``evaluate.refine_steps`` > 0, the mu-decode max error and Table 2 again with
  each drawing's posterior mean refined (model/inference.py): the ``+refined`` family's numbers
  (columns ``*_refined``).

``--rescore DIR`` scores a model saved with ``--save`` (its ``model.safetensors``) without
training it again, as a row of ``--label`` and the single ``--recipes`` name.

``--pca`` adds the linear baseline of the same latent size (model/pca.py) scored the same way.
Each row is appended as one JSON line to ``--log`` and the table is printed. Run it alone on
the machine: a second process halves the samples/s of both.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.core.config import ConfigError  # noqa: E402
from trajectory_lib.evaluation.config import EvalConfig  # noqa: E402
from trajectory_lib.evaluation.run import command_sets  # noqa: E402
from trajectory_lib.evaluation.study import evaluate_model  # noqa: E402
from trajectory_lib.model.config import LossConfig, TrainSection, recipes  # noqa: E402
from trajectory_lib.model.inference import Refinement, refine_posterior  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402
from trajectory_lib.model.training import train  # noqa: E402


def parse_sets(items: list[str]) -> dict[str, dict[str, dict[str, Any]]]:
    """``RECIPE:section.key=JSON`` -> {recipe: {section: {key: value}}}."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for item in items:
        try:
            head, value = item.split("=", 1)
            recipe, path = head.split(":", 1)
            section, key = path.split(".", 1)
            parsed = json.loads(value)
        except ValueError:  # a missing separator, or a value that is not JSON
            raise SystemExit(f"--set {item!r}: must be RECIPE:section.key=JSON") from None
        out.setdefault(recipe, {}).setdefault(section, {})[key] = parsed
    return out


def recipe_sections(train_section: dict[str, Any], recipe: str, extra: dict[str, dict[str, Any]],
                    latent: int) -> TrainSection:
    """The recipe's configuration for ``latent`` (its ``by_latent`` overrides included) with the
    command line's overrides on top; a variant named ``BASE+TAG`` starts from recipe BASE."""
    known = recipes(train_section)
    base = known.get(recipe.split("+", 1)[0])
    if base is None:
        raise SystemExit(f"recipe {recipe!r}: must be one of {sorted(known)} (or BASE+TAG)")
    size = {int(k): v or {} for k, v in (base.get("by_latent") or {}).items()}.get(latent, {})
    over = {s: {**(base.get(s) or {}), **(size.get(s) or {}), **(extra.get(s) or {})} for s in ("model", "loss", "loop")}
    try:
        return TrainSection.from_dict({**train_section, "recipes": {**(train_section.get("recipes") or {}), recipe: over}},
                                      recipe=recipe, latent=latent)
    except ConfigError as exc:  # a bad --set value: one line, as the catalog's own errors
        raise SystemExit(f"recipe {recipe!r}: {exc}") from None


Refining = tuple[LossConfig, Refinement] | None


def split_originals(manifest: Path, split: str) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(joints (n, L, 7), labels (n,)) of a split's original drawings (no augmented copies), one
    pair per shard that has any, in file order."""
    import h5py

    from trajectory_lib.dataset.shards import SPLITS
    from trajectory_lib.sketches.canvas import is_augmented

    for entry in json.loads(manifest.read_text())["shards"]:
        with h5py.File(manifest.parent / entry["file"], "r") as f:
            keep = [i for i, (k, s) in enumerate(zip(f["key_id"][:], f["split"][:]))
                    if s == SPLITS.index(split) and not is_augmented(k.decode())]
            if keep:
                yield f["joints"][:][keep], f["label"][:][keep]


@torch.no_grad()
def mu_tip_errors(model: torch.nn.Module, manifest: Path, split: str, refinement: Refining = None
                  ) -> tuple[float, float]:
    """Mean over the split's original drawings (no augmented copies) of the (max, mean) over the
    path of the z = mu tip error, cm (mu refined per drawing with a ``refinement``)."""
    fk = TorchFK()
    mx, mn = [], []
    for x_all, lab_all in split_originals(manifest, split):
        for i in range(0, len(x_all), 256):
            x = torch.as_tensor(x_all[i:i + 256])
            y = model.one_hot(torch.as_tensor(lab_all[i:i + 256].astype(np.int64)))
            mu, _ = refine_posterior(model, x, y, *refinement, fk=fk) if refinement else model.encode(x, y)
            d = fk.tip_distances(model.decode(mu, y, model.input_noise(x)), x)
            mx.append(d.amax(1))
            mn.append(d.mean(1))
    return 100 * float(torch.cat(mx).mean()), 100 * float(torch.cat(mn).mean())


def table2(model: torch.nn.Module, manifest: Path, eval_section: dict[str, Any], refinement: Refining = None,
           suffix: str = "") -> dict[str, float]:
    """Table 2's means on the test and train command paths, and on test and val under the
    paper's two noises (``_gauss``, ``_unif``): val to choose settings by, test to report."""
    base = replace(EvalConfig.from_dict(eval_section), noise_sweep=(), conditions=("clean", "gaussian", "uniform"))
    out = {}
    for main, compare in (("test", "train"), ("val", None)):
        cfg = replace(base, split=main, compare_split=compare)
        ev = evaluate_model(model, {}, command_sets(manifest, cfg), cfg, extras=False, refinement=refinement)
        split, condition = np.asarray(ev.paths["split"]), np.asarray(ev.paths["condition"])
        for s in (main, compare) if compare else (main,):
            for c, tag in (("clean", ""), ("gaussian", "_gauss"), ("uniform", "_unif")):
                sel = (split == s) & (condition == c)
                if not sel.any():
                    continue
                out[f"ap_{s}{tag}{suffix}_cm"] = float(np.mean(np.asarray(ev.paths["path_accuracy_cm"])[sel]))
                if not tag:
                    out[f"rp_{s}{suffix}_cm"] = float(np.mean(np.asarray(ev.paths["path_repeatability_cm"])[sel]))
    return out


def scores(model: torch.nn.Module, loss: LossConfig, manifest: Path, eval_section: dict[str, Any]) -> dict[str, Any]:
    """mu-decode errors and Table 2, amortized and (with ``refine_steps``) refined."""
    tip_max, tip_mean = mu_tip_errors(model, manifest, "test")
    out = {"test_tip_max_cm": tip_max, "test_tip_mean_cm": tip_mean, **table2(model, manifest, eval_section)}
    cfg = EvalConfig.from_dict(eval_section)
    if cfg.refine_steps:
        refinement = (loss, Refinement(cfg.refine_steps, cfg.refine_learning_rate))
        out["test_tip_max_refined_cm"] = mu_tip_errors(model, manifest, "test", refinement)[0]
        out.update(table2(model, manifest, eval_section, refinement, "_refined"), refine_steps=cfg.refine_steps,
                   refine_learning_rate=cfg.refine_learning_rate)
    return out


def rescore(path: Path, args: argparse.Namespace, eval_section: dict[str, Any]) -> dict[str, Any]:
    from trajectory_lib.model.checkpoint import load_weights
    from trajectory_lib.model.config import loss_from_dict

    if "," in args.recipes or args.pca:
        raise SystemExit("--rescore scores one saved model: give its recipe name alone in --recipes, without --pca")
    model, meta = load_weights(path / "model.safetensors")
    version = json.loads(args.manifest.read_text())["dataset_version"]
    if meta.get("dataset_version") != version:
        raise SystemExit(f"{path} was trained on dataset {meta.get('dataset_version')}, --manifest is {version}")
    return {"label": args.label, "recipe": args.recipes, "latent": int(meta["model_config"]["latent"]),
            "rescored": str(path), **scores(model, loss_from_dict(meta["loss_config"]), args.manifest, eval_section),
            "manifest": str(args.manifest), "dataset_version": version}


def host_cpu() -> str:
    """The CPU as /proc/cpuinfo names it, with its family and model (AMD names every EPYC alike)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    field = {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in info.split("\n\n")[0].splitlines())}
    bf16 = " avx512_bf16" if "avx512_bf16" in field.get("flags", "").split() else ""
    return f"{field.get('model name', '?')} (family {field.get('cpu family', '?')}, model {field.get('model', '?')}){bf16}"


def run_recipe(recipe: str, section: TrainSection, manifest: Path, args: argparse.Namespace, eval_section: dict
               ) -> dict[str, Any]:
    model_cfg = replace(section.model, latent=args.latent)
    loop = replace(section.loop, progress=False, epochs=args.epochs)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="exp-") as tmp:
        out = args.save / f"{args.label}_{recipe}_latent{args.latent}" if args.save else tmp
        res = train(model_cfg, section.loss, loop, manifest, out, resume=False, recipe=recipe.split("+", 1)[0])
        # as the sidecar records it (auto: bfloat16 only where the CPU has it natively); read before
        # a temporary folder goes
        precision = json.loads(res.sidecar.read_text())["train_config"]["precision"]
    minutes = (time.perf_counter() - t0) / 60
    best = next(h for h in res.history if h.epoch == res.best_epoch)
    last = res.history[-1]
    model = res.model.cpu().eval()
    row = {"label": args.label, "recipe": recipe, "latent": args.latent, "steps": last.step,
           "best_step": best.step, "epochs": res.epochs_run, "stopped_early": res.stopped_early,
           "minutes": round(minutes, 2), "samples_per_s": round(float(np.median([h.samples_per_s for h in res.history])), 1),
           "val_mae": best.val["mae"], "val_kl": best.val["kl"], "active_units": best.val["active_units"],
           "val_tip_max_cm": 100 * best.val["tip_max"], **scores(model, section.loss, manifest, eval_section),
           "manifest": str(manifest),
           "dataset_version": res.dataset_version,
           # the precision the loop ran in and the host: rows of different CPU types are not alike
           "precision": precision, "host": host_cpu(),
           "config": {"model": model_cfg.__dict__, "loss": section.loss.__dict__, "loop": loop.__dict__}}
    return row


def pca_row(manifest: Path, args: argparse.Namespace, eval_section: dict) -> dict[str, Any]:
    from trajectory_lib.model.pca import fit_pca

    t0 = time.perf_counter()
    model = fit_pca(manifest, args.latent)
    minutes = (time.perf_counter() - t0) / 60
    tip_max, tip_mean = mu_tip_errors(model, manifest, "test")
    return {"label": args.label, "recipe": "pca", "latent": args.latent, "steps": 0, "minutes": round(minutes, 2),
            "test_tip_max_cm": tip_max, "test_tip_mean_cm": tip_mean, **table2(model, manifest, eval_section),
            "manifest": str(manifest), "dataset_version": model.meta.get("dataset_version")}


COLUMNS = [("label", "{}"), ("recipe", "{}"), ("latent", "{}"), ("steps", "{}"), ("minutes", "{:.1f}"), ("samples_per_s", "{:.0f}"),
           ("val_mae", "{:.4f}"), ("val_kl", "{:.1f}"), ("active_units", "{:.0f}"), ("test_tip_max_cm", "{:.2f}"),
           ("test_tip_mean_cm", "{:.2f}"), ("ap_test_cm", "{:.2f}"), ("rp_test_cm", "{:.2f}"),
           ("ap_train_cm", "{:.2f}"), ("rp_train_cm", "{:.2f}"), ("test_tip_max_refined_cm", "{:.2f}"),
           ("ap_test_refined_cm", "{:.2f}"), ("rp_test_refined_cm", "{:.2f}"), ("ap_train_refined_cm", "{:.2f}"),
           ("ap_val_cm", "{:.2f}"), ("ap_val_gauss_cm", "{:.2f}"), ("ap_val_unif_cm", "{:.2f}"),
           ("ap_test_gauss_cm", "{:.2f}"), ("ap_test_unif_cm", "{:.2f}")]


def print_table(rows: list[dict[str, Any]]) -> None:
    print("| " + " | ".join(c for c, _ in COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for r in rows:
        print("| " + " | ".join(f.format(r[c]) if r.get(c) is not None else "-" for c, f in COLUMNS) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--manifest", type=Path, help="the dataset's shard manifest (required unless --table)")
    p.add_argument("--table", action="store_true", help="print the table of every row in --log and stop")
    p.add_argument("--recipes", default="paper,fit")
    p.add_argument("--latent", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=None, help="step budget (default: the recipe's)")
    p.add_argument("--epochs", type=int, default=10_000, help="epoch cap (the step budget normally ends a run)")
    p.add_argument("--set", action="append", default=[], help="RECIPE:section.key=JSON override")
    p.add_argument("--pca", action="store_true", help="add the pca baseline of the same latent size")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--label", default="")
    p.add_argument("--save", type=Path, help="keep each training's folder (weights, checkpoint) under this folder")
    p.add_argument("--rescore", type=Path, help="score this --save folder's model instead of training "
                   "(--recipes: its one recipe name, for the row)")
    p.add_argument("--log", type=Path, default=ROOT / "benchmarks" / "results" / "train_experiments.jsonl")
    args = p.parse_args(argv)
    if args.table:
        print_table([json.loads(line) for line in args.log.read_text().splitlines() if line.strip()])
        return 0
    if args.manifest is None:
        p.error("--manifest is required")
    torch.set_num_threads(args.threads)
    catalog = Catalog.load(None)
    extra = parse_sets(args.set)
    rows = []
    if args.rescore:
        rows.append(rescore(args.rescore, args, catalog.evaluate_defaults))
    elif args.pca:
        rows.append(pca_row(args.manifest, args, catalog.evaluate_defaults))
    for recipe in [r for r in args.recipes.split(",") if r and not args.rescore]:
        over = extra.get(recipe, {})
        if args.max_steps is not None:  # a recipe's own --set loop.max_steps wins
            over = {**over, "loop": {"max_steps": args.max_steps, **over.get("loop", {})}}
        section = recipe_sections(catalog.train_defaults, recipe, over, args.latent)
        rows.append(run_recipe(recipe, section, args.manifest, args, catalog.evaluate_defaults))
        print_table(rows[-1:])
        sys.stdout.flush()
    args.log.parent.mkdir(parents=True, exist_ok=True)
    with args.log.open("a") as fh:
        for r in rows:
            fh.write(json.dumps(r, default=str) + "\n")
    print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
