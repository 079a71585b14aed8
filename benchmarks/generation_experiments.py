"""Samplers of a trained CVAE side by side: what each draws, scored by the dataset's recogniser.

    python benchmarks/generation_experiments.py --data-root DIR [--model-uri models:/cvae-latent64-fit@champion]
        [--samplers prior,standard,aggregate,posterior,diffusion] [--guidance 0,1,2] [--n 64]
        [--reference val] [--check 0] [--label NAME] [--log benchmarks/results/generation_experiments.jsonl]

Every sampler draws ``n`` codes per task for the same decoder; the drawings are repaired and
rendered as the robot would draw them (generation/quality.py) and scored against the real
drawings of ``--reference`` (val chooses, test reports; the train split is the memorisation
reference) with the columns of evaluation/generation_quality.py: recognised (and its worst
task), diversity, Fréchet distance, memorisation ratio. ``--check K`` also runs the first K
drawings per task through the robot checks (feasible after repair). Samplers:

* ``prior``: the model's p(z | y) (the learned diagonal Gaussian per task of recipe fit);
* ``standard``: N(0, I), the paper's prior;
* ``aggregate``: a full-covariance Gaussian fitted to the posterior means of 256 train drawings
  per task (generation/generate.py);
* ``posterior``: the aggregate posterior itself, z ~ q(z | x, y) of a random train drawing of the
  task (a VampPrior whose pseudo-inputs are the train set: it redraws train drawings);
* ``posterior-t<tau>``: the same with the posterior's spread times tau (further from the drawing);
* ``kde<r>``: a Parzen-window density on the task's train posterior means, bandwidth r
  (latent units): a train drawing's code plus N(0, r^2 I), the trade-off between redrawing a
  train drawing (small r) and the holes between them (large r);
* ``mix<a>``: between the posterior means of two random train drawings of the task, at alpha
  uniform in [a, 1 - a] (latent interpolation, the paper's Fig. 5, as a sampler);
* ``kdecov<r>``: a train drawing's code plus r times a draw of N(0, Sigma_y), the task's code
  covariance (a kernel shaped like the data, Silverman 1986 sec. 4.2.1, instead of isotropic);
* ``kdenn<c>``: ``kde`` with the bandwidth c times the task's code spacing (the median distance
  from a train code to its nearest other one, per latent dimension: model/latent_prior.py
  ``code_spacing``), so that the window shrinks as the codes get denser (more train drawings);
  ``kdenn1.0`` is what the default ``parzen`` prior draws;
* ``kderef<r>``: the Parzen window on refined codes (100 Adam steps on each drawing's own loss,
  model/inference.py) of 128 train drawings per task: centres that decode closer to their drawing;
* ``smote<m>[n<r>]``: a train drawing's code moved a uniform fraction of the way toward one of
  its m nearest codes of the task (Chawla et al. 2002, SMOTE, in latent space), plus N(0, r^2 I);
* ``<base>+mc<k>``: k steps of the decode-encode Markov chain z <- z' ~ q(z | decode(z), y) from
  the base sampler's codes (Rezende et al. 2014, app. F; Arulkumaran et al. 2016, "Improving
  sampling from generative autoencoders with Markov chains"): pulls codes out of the holes
  toward where the encoder puts drawings;
* ``diffusion``: a conditional latent diffusion model fitted to train codes
  (model/latent_prior.py), at each ``--guidance`` weight.

Each row is appended to ``--log`` as one JSON line (sampler, settings, model, reference, seconds,
metrics); the table is printed. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.core.catalog import Catalog  # noqa: E402
from trajectory_lib.core.seeding import seed_int  # noqa: E402
from trajectory_lib.evaluation import generation_quality as gq  # noqa: E402
from trajectory_lib.evaluation.commands import dataset_scene  # noqa: E402
from trajectory_lib.evaluation.recogniser import RecogniserConfig, fit_or_load, load_rasters, split_drawings  # noqa: E402
from trajectory_lib.generation.config import GenerateConfig  # noqa: E402
from trajectory_lib.generation.generate import aggregate_posterior, decode_drawings  # noqa: E402
from trajectory_lib.generation.quality import SourceJoints, checked, drawn, real_joints  # noqa: E402
from trajectory_lib.model.latent_prior import DiffusionConfig, LatentDiffusion, code_spacing, train_codes  # noqa: E402
from trajectory_lib.model.registry import load_model, tracking_uri  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402


def _task_codes(model, label: int, ctx: dict) -> torch.Tensor:
    """The posterior means of the task's train drawings, once per task."""
    cache = ctx.setdefault("task_codes", {})
    if label not in cache:
        mine = np.nonzero(ctx["train_y"] == label)[0]
        cache[label] = model.encode(torch.as_tensor(ctx["train_x"][mine]),
                                    model.one_hot(torch.full((len(mine),), label)))[0]
    return cache[label]


def _refined_codes(model, label: int, ctx: dict, per_task: int = 128) -> torch.Tensor:
    """Refined posterior means (model/inference.py) of up to ``per_task`` train drawings of the task."""
    from trajectory_lib.model.inference import Refinement, refine_posterior
    from trajectory_lib.model.config import loss_from_dict

    cache = ctx.setdefault("refined_codes", {})
    if label not in cache:
        mine = np.nonzero(ctx["train_y"] == label)[0]
        mine = np.random.default_rng(label).permutation(mine)[:per_task]
        x = torch.as_tensor(ctx["train_x"][mine])
        y = model.one_hot(torch.full((len(mine),), label))
        t0 = time.perf_counter()
        cache[label] = torch.cat([refine_posterior(model, x[s:s + 64], y[s:s + 64], loss_from_dict(ctx["meta"]["loss_config"]),
                                                   Refinement(100, 0.05))[0] for s in range(0, len(x), 64)])
        print(f"  refined {len(x)} train codes of task {label} in {time.perf_counter() - t0:.0f} s", flush=True)
    return cache[label]


def codes_for(sampler: str, model, label: int, n: int, gen: torch.Generator, ctx: dict) -> torch.Tensor:
    y = model.one_hot(torch.full((n,), label))
    if "+mc" in sampler:  # <base>+mc<k>: k steps of the decode-encode chain from the base sampler's codes
        base, steps = sampler.split("+mc")
        z = codes_for(base, model, label, n, gen, ctx)
        for _ in range(int(steps)):
            mu, logvar = model.encode(model.decode(z, y), y)
            z = mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
        return z
    k = model.cfg.latent
    if sampler == "prior":
        return model.sample_prior(y, gen) if hasattr(model, "sample_prior") else torch.randn((n, k), generator=gen)
    if sampler == "standard":
        return torch.randn((n, k), generator=gen)
    if sampler == "aggregate":
        mean, chol = aggregate_posterior(model, ctx["manifest"], label, 256)
        return (mean + torch.randn((n, k), generator=gen, dtype=torch.float64) @ chol.T).float()
    if sampler.startswith("posterior"):  # posterior-t<tau>: the posterior's spread times tau
        tau = float(sampler.split("-t")[1]) if "-t" in sampler else 1.0
        mine = np.nonzero(ctx["train_y"] == label)[0]
        pick = mine[torch.randint(0, len(mine), (n,), generator=gen).numpy()]
        mu, logvar = model.encode(torch.as_tensor(ctx["train_x"][pick]), y)
        return mu + tau * torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen)
    if sampler.startswith("kdecov"):  # kdecov<r>: the kernel shaped like the task's codes, r times their covariance
        r = float(sampler[6:])
        mu = _task_codes(model, label, ctx)
        chol = torch.linalg.cholesky(torch.cov(mu.T.double()) + 1e-6 * torch.eye(k, dtype=torch.float64)).float()
        pick = torch.randint(0, len(mu), (n,), generator=gen)
        return mu[pick] + r * torch.randn((n, k), generator=gen) @ chol.T
    if sampler.startswith("smote"):  # smote<m>[n<r>]: toward one of the m nearest codes of the task, plus N(0, r^2 I)
        m, _, r = sampler[5:].partition("n")
        mu = _task_codes(model, label, ctx)
        d = torch.cdist(mu, mu)
        d.fill_diagonal_(float("inf"))
        nn_idx = d.topk(int(m), largest=False).indices  # (N, m)
        i = torch.randint(0, len(mu), (n,), generator=gen)
        j = nn_idx[i, torch.randint(0, int(m), (n,), generator=gen)]
        u = torch.rand((n, 1), generator=gen)
        return mu[i] + u * (mu[j] - mu[i]) + float(r or 0) * torch.randn((n, k), generator=gen)
    if sampler.startswith("kdenn"):  # kdenn<c>: the Parzen window, bandwidth c x the task's median code spacing
        mu = _task_codes(model, label, ctx)
        spacing = ctx.setdefault("spacing", {}).setdefault(label, code_spacing(mu))
        r = float(sampler[5:]) * spacing
        pick = torch.randint(0, len(mu), (n,), generator=gen)
        return mu[pick] + r * torch.randn((n, k), generator=gen)
    if sampler.startswith("kderef"):  # kderef<r>: the Parzen window on refined codes of train drawings
        r = float(sampler[6:])
        mu = _refined_codes(model, label, ctx)
        pick = torch.randint(0, len(mu), (n,), generator=gen)
        return mu[pick] + r * torch.randn((n, k), generator=gen)
    if sampler.startswith("kde"):  # kde<r>: a Parzen window on the train posterior means, bandwidth r
        r = float(sampler[3:])
        mine = np.nonzero(ctx["train_y"] == label)[0]
        pick = mine[torch.randint(0, len(mine), (n,), generator=gen).numpy()]
        mu = model.encode(torch.as_tensor(ctx["train_x"][pick]), y)[0]
        return mu + r * torch.randn(mu.shape, generator=gen)
    if sampler.startswith("mix"):  # mix<a>: between the posterior means of two train drawings, alpha ~ U(a, 1 - a)
        a = float(sampler[3:] or 0.25)
        mine = np.nonzero(ctx["train_y"] == label)[0]
        i, j = (mine[torch.randint(0, len(mine), (n,), generator=gen).numpy()] for _ in range(2))
        mi = model.encode(torch.as_tensor(ctx["train_x"][i]), y)[0]
        mj = model.encode(torch.as_tensor(ctx["train_x"][j]), y)[0]
        alpha = a + (1 - 2 * a) * torch.rand((n, 1), generator=gen)
        return (1 - alpha) * mi + alpha * mj
    if sampler.startswith("diffusion"):
        return ctx["diffusion"].sample(torch.full((n,), label), gen, guidance=ctx["guidance"])
    raise ValueError(f"sampler {sampler!r}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-root", required=True)
    ap.add_argument("--model-uri", default="models:/cvae-latent64-fit@champion")
    ap.add_argument("--model-dir", type=Path, help="a folder with model.safetensors (train_experiments.py --save) "
                                                   "instead of a registered model")
    ap.add_argument("--samplers", default="prior,standard,aggregate,posterior,diffusion")
    ap.add_argument("--guidance", default="0")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--reference", default="val", choices=("val", "test"))
    ap.add_argument("--check", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--diffusion", default="{}", help="DiffusionConfig overrides as JSON")
    ap.add_argument("--repair", default="{}", help="generate.repair overrides as JSON (RepairConfig fields)")
    ap.add_argument("--pen", default="heights", choices=("heights", "head", "both"),
                    help="the pen state repair draws with: read from the decoded heights, the model's pen head "
                         "(model.pen_head), or each sampler twice, once with each")
    ap.add_argument("--label", default="")
    ap.add_argument("--log", default=str(ROOT / "benchmarks" / "results" / "generation_experiments.jsonl"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    catalog = Catalog.load(args.data_root)
    manifest = catalog.path("shard_manifest", format="simplified")
    uri = tracking_uri(catalog.path("model_registry"))
    version = json.loads(Path(manifest).read_text())["dataset_version"]
    rcfg = RecogniserConfig()
    rec, rdir = fit_or_load(manifest, catalog.path("recogniser", dataset_version=version, settings_key=rcfg.key()),
                            rcfg, uri, progress=print)
    data = load_rasters(rdir)
    if args.model_dir:
        from trajectory_lib.model.checkpoint import load_weights

        found = sorted(args.model_dir.rglob("model.safetensors"))
        if len(found) != 1:
            raise SystemExit(f"{args.model_dir}: expected one model.safetensors, found {len(found)}")
        model, meta = load_weights(found[0])
        meta.setdefault("run_id", str(found[0].parent))
        meta.setdefault("tasks", json.loads(Path(manifest).read_text())["tasks"])
        args.model_uri = str(found[0].parent)
    else:
        model, meta = load_model(args.model_uri, uri, manifest_path=manifest)
    model.eval()
    tasks = list(meta["tasks"])
    scene, tip = dataset_scene(manifest)
    robot = PandaModel(tip_offset=tip)
    gen_settings = dict(catalog.generate_defaults)
    repair_overrides = json.loads(args.repair)
    if repair_overrides:
        gen_settings["repair"] = {**(gen_settings.get("repair") or {}), **repair_overrides}
    cfg = GenerateConfig.from_dict(gen_settings)
    real = real_joints(manifest, args.reference, args.n)
    ref_drawn = drawn(real.source, real.joints, {}, robot, scene, cfg)
    ref = gq.reference(rec, ref_drawn, data["train_y"], data["train_x"])
    train_x, train_y, _ = split_drawings(manifest, "train")
    ctx = {"manifest": manifest, "train_x": train_x, "train_y": train_y, "meta": meta}
    rows = [("real-" + args.reference, {}, 0.0, gq.quality_rows(ref_drawn, ref, rec, {}))]
    runs = []
    for sampler in args.samplers.split(","):
        extra: dict = {}
        fit_s = 0.0
        if sampler == "diffusion":
            dcfg = DiffusionConfig(**json.loads(args.diffusion))
            t0 = time.perf_counter()
            z, lab = train_codes(model, train_x, train_y, dcfg.samples_per_drawing, args.seed)
            diff = LatentDiffusion(model.cfg.latent, len(tasks), dcfg).fit(
                z, lab, progress=lambda s, n, loss: print(f"  diffusion {s}/{n}: loss {loss:.3f}", flush=True))
            fit_s = time.perf_counter() - t0
            ctx["diffusion"] = diff
            for w in [float(g) for g in args.guidance.split(",")]:
                runs.append((f"diffusion-w{w:g}", {**json.loads(args.diffusion), "guidance": w}, fit_s))
        else:
            runs.append((sampler, extra, fit_s))
    if repair_overrides:
        runs = [(name, {**settings, "repair": repair_overrides}, fit_s) for name, settings, fit_s in runs]
        rows = [(rows[0][0], {"repair": repair_overrides}, *rows[0][2:])]
    pen_modes = ("heights", "head") if args.pen == "both" else (args.pen,)
    if "head" in pen_modes and not getattr(model.cfg, "pen_head", False):
        raise SystemExit(f"--pen {args.pen}: the model has no pen head (model.pen_head)")
    for name, settings, fit_s in runs:
        t0 = time.perf_counter()
        ctx["guidance"] = settings.get("guidance", 0.0)
        joints, pens = {}, {}
        with torch.no_grad():
            for k, task in enumerate(tasks):
                gen = torch.Generator().manual_seed(seed_int(args.seed, task, name))
                z = codes_for(name, model, k, args.n, gen, ctx)
                joints[k], pens[k] = decode_drawings(model, z, model.one_hot(torch.full((args.n,), k)))
        if name.startswith("kdenn"):  # the bandwidth it used, per task
            settings = {**settings, "bandwidth": {tasks[k]: round(float(name[5:]) * v, 4)
                                                  for k, v in ctx["spacing"].items()}}
        gen_s = time.perf_counter() - t0
        for mode in pen_modes:
            t1 = time.perf_counter()
            src = SourceJoints(name, tasks, joints, {k: [""] * args.n for k in joints}, pens if mode == "head" else None)
            readies = checked(src, args.check, args.seed, robot, scene, cfg, cfg.feasibility.pen_compliance_mm) \
                if args.check else {}
            d = drawn(name, joints, readies, robot, scene, cfg, pen_down=pens if mode == "head" else None)
            label = name if args.pen == "heights" else f"{name}/pen-{mode}"
            rows.append((label, {**settings, "pen": mode}, fit_s + gen_s + time.perf_counter() - t1,
                         gq.quality_rows(d, ref, rec, {})))
    print(f"\nmodel {args.model_uri} (run {meta['run_id'][:8]}), dataset {version}, reference: real {args.reference} "
          f"drawings; recogniser val accuracy {rec.info['val_accuracy']:.1%}\n")
    print(f"{'source':<18}{'n':>5}{'recog':>8}{'worst':>8}{'divers':>8}{'Fréchet':>9}{'memo':>7}{'feas':>7}{'s':>7}")
    with open(args.log, "a") as log:
        for name, settings, secs, rs in rows:
            a = rs[-1]
            worst = min(r["recognised"] for r in rs[:-1])
            print(f"{name:<18}{a['n']:>5}{a['recognised']:>8.1%}{worst:>8.1%}{a['diversity']:>8.2f}{a['frechet']:>9.0f}"
                  f"{a['memorisation_ratio']:>7.2f}{a['feasible_after_repair']:>7.0%}{secs:>7.0f}")
            log.write(json.dumps({"label": args.label, "date": time.strftime("%Y-%m-%d %H:%M"), "sampler": name,
                                  "settings": settings, "model_uri": args.model_uri, "run_id": meta["run_id"],
                                  "dataset_version": version, "reference": args.reference, "n_per_task": args.n,
                                  "seed": args.seed, "repair": repair_overrides, "seconds": round(secs, 1), "worst_task": worst,
                                  **{k: a[k] for k in ("recognised", "diversity", "frechet", "nearest_train",
                                                       "memorisation_ratio", "feasible_after_repair", "n_checked")},
                                  "per_task": {r["task"]: r["recognised"] for r in rs[:-1]}}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
