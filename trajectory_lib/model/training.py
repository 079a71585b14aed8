"""The CVAE training loop (SPEC 6): mini-batches, early stopping, a step budget, resumable.

The recipe is configuration (config.py): the paper's RMSprop at a constant rate, KL weight 1
from step 0 and early stopping on the validation loss, or AdamW with a warm-up + cosine
schedule, KL warm-up, free bits, gradient clipping and early stopping on the validation tip
error. Learning rate and KL scale are pure functions of the optimiser step (``schedule``),
which is why a resumed run stays bit-equal.

``train(...)`` knows nothing of Prefect or MLflow: it reports each epoch to plain callbacks
(``callback(metrics)`` or ``callback.on_epoch_end(metrics)``) and writes into ``out_dir``::

    checkpoint.safetensors   after every epoch: resume point (checkpoint.py)
    model.safetensors        the best weights so far, with model.json (sidecar)

Reproducibility: the model is initialised from ``seed``; the batch order and the
reparameterisation noise of epoch e are drawn from generators seeded by (seed, e), and the
validation noise from (seed, "val"), so an epoch's computation depends only on the state at
its start. A killed run resumed from its last checkpoint therefore ends bit-equal (CPU) to an
uninterrupted one. CUDA is used when available (``device: auto``), with the same code.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import os
import random
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from trajectory_lib import __version__
from trajectory_lib.core.fileio import exclusive_lock
from trajectory_lib.core.seeding import seed_int
from trajectory_lib.dataset.versions import pinned
from trajectory_lib.model.checkpoint import (CHECKPOINT, SIDECAR, WEIGHTS, config_dict, load_checkpoint,
                                             read_checkpoint_state, save_checkpoint, save_weights)
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig, check_pen_head
from trajectory_lib.model.cvae import CVAE
from trajectory_lib.model.data import ShardBatches, split_moments
from trajectory_lib.model.pca import fit_pca_on, residual_components
from trajectory_lib.model.losses import cvae_loss
from trajectory_lib.model.torch_fk import TorchFK

PARTS = ("total", "recon", "mae", "kl", "task_space", "tip_smax", "stroke", "pen", "pen_state")
OPTIONAL_PARTS = ("task_space", "tip_smax", "stroke", "pen", "pen_state")  # NaN when the loss does not compute them
# validation only, decoded from z = mu: pen-tip error (m) max and mean over the path, per-sample
# means; active units (Burda et al. 2016: Cov_x E[z_k | x] > 0.01)
VAL_EXTRAS = ("tip_max", "tip_mean", "active_units")


@dataclass(frozen=True)
class EpochMetrics:
    epoch: int  # 1-based
    train: dict[str, float]  # loss parts (losses.py), sample-weighted means over the epoch
    val: dict[str, float]  # the same on the validation split; task_space always (pen tip, m)
    samples_per_s: float  # training samples per second of the training phase
    seconds: float  # the whole epoch, validation included
    best_epoch: int
    best_val_loss: float  # the val loss at best_epoch
    improved: bool  # the monitored value (train_config.monitor) improved
    step: int = 0  # optimiser steps done at the end of the epoch
    lr: float = float("nan")  # learning rate of the epoch's last step

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EpochMetrics":
        return cls(**d)


class Diverged(FloatingPointError):
    """A non-finite training loss: the epoch's checkpoint is not written, the last good one stays."""


@dataclass(frozen=True)
class TrainResult:
    out_dir: Path
    weights: Path  # model.safetensors: the best epoch's weights
    sidecar: Path  # model.json
    checkpoint: Path
    best_epoch: int
    best_val_loss: float
    epochs_run: int
    stopped_early: bool
    history: list[EpochMetrics]
    model_config: ModelConfig
    loss_config: LossConfig
    train_config: TrainConfig
    tasks: list[str]
    dataset_version: str
    device: str
    model: Any = field(default=None, repr=False, compare=False)  # the CVAE holding the best weights
    recipe: str = "paper"  # the recipe's name (config.py): names the model family


Callback = Callable[[EpochMetrics], Any]


# overrides loop.threads: processes that share the cores (two trainings, a test suite's
# workers) each take fewer, since an oversubscribed OpenMP pool slows every step several times
THREADS_ENV = "TRAJECTORY_TORCH_THREADS"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def resolve_precision(precision: str, device: torch.device) -> str:
    """``loop.precision`` as the loop runs it: ``auto`` is bfloat16 where the hardware computes it
    natively (a CPU with AVX-512 BF16, a CUDA GPU that supports it), else float32 (an emulated
    bfloat16 would be slower than float32)."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bfloat16" if torch.cuda.is_bf16_supported() else "float32"
    return "bfloat16" if torch.cpu._is_avx512_bf16_supported() else "float32"  # AMX CPUs have it too


def schedule(cfg: TrainConfig, loss_cfg: LossConfig, step: int, total_steps: int) -> tuple[float, float]:
    """(learning rate, KL scale) of optimiser step ``step`` (0-based) of ``total_steps``."""
    lr = cfg.learning_rate
    if cfg.lr_schedule == "warmup_cosine":
        if step < cfg.warmup_steps:
            lr *= (step + 1) / cfg.warmup_steps
        else:
            span = max(total_steps - cfg.warmup_steps, 1)
            lr *= 0.5 * (1 + math.cos(math.pi * min((step - cfg.warmup_steps) / span, 1.0)))
    kl_scale = min(1.0, (step + 1) / loss_cfg.kl_warmup_steps) if loss_cfg.kl_warmup_steps else 1.0
    return lr, kl_scale


def tip_temperature_at(loss_cfg: LossConfig, step: int, total_steps: int) -> float:
    """The tip term's temperature (losses.py) at optimiser step ``step`` of ``total_steps``:
    ``tip_temperature`` throughout, or, with ``tip_temperature_start`` > 0, geometric from it at
    step 0 to ``tip_temperature`` at the last step (a temperature is a scale: equal ratios per step)."""
    start, end = loss_cfg.tip_temperature_start, loss_cfg.tip_temperature
    if start <= 0:
        return end
    return start * (end / start) ** min(step / max(total_steps - 1, 1), 1.0)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(model.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay,
                                 fused=cfg.fused_optimizer or None)
    return torch.optim.RMSprop(model.parameters(), lr=cfg.learning_rate, alpha=cfg.rmsprop_alpha,
                               eps=cfg.rmsprop_eps, weight_decay=cfg.weight_decay)


def _code_digest() -> str:
    """sha256 of the source of the modules that define the computation: a resumed run must
    have been made by the same code."""
    here = Path(__file__).parent
    h = hashlib.sha256()
    for name in ("config.py", "cvae.py", "data.py", "losses.py", "torch_fk.py", "training.py", "checkpoint.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:16]


def _fingerprint(model_cfg: ModelConfig, loss_cfg: LossConfig, train_cfg: TrainConfig, dataset_version: str) -> str:
    """What a resumed run must share with the checkpoint (configuration, dataset, code);
    epochs (may grow), threads, device, preload, stream_copy and progress do not change the computation's
    definition (threads: float sums may differ in the last bits; resume with the same count for
    bit-equality)."""
    free = ("epochs", "threads", "device", "preload", "stream_copy", "progress")
    # precision as this machine runs it: an `auto` training gets a folder per resolved precision,
    # and a checkpoint made in bfloat16 is not resumed in float32
    resolved = replace(train_cfg, precision=resolve_precision(train_cfg.precision, resolve_device(train_cfg.device)))
    loop = {k: v for k, v in asdict(resolved).items() if k not in free}
    blob = json.dumps({"model": asdict(model_cfg), "loss": asdict(loss_cfg), "loop": loop, "data": dataset_version,
                       "code": _code_digest()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_key(model_cfg: ModelConfig, loss_cfg: LossConfig, train_cfg: TrainConfig, dataset_version: str) -> str:
    """Names one training (its folder): the fingerprint plus the epoch budget, so trainings with
    other settings, code or budgets never share a checkpoint or weights."""
    return hashlib.sha256(f"{_fingerprint(model_cfg, loss_cfg, train_cfg, dataset_version)}/{train_cfg.epochs}"
                          .encode()).hexdigest()[:10]


TRAIN_LOCK = ".train.lock"  # in the training folder: one trainer per checkpoint


def train(model_cfg: ModelConfig, loss_cfg: LossConfig, train_cfg: TrainConfig, manifest_path: str | os.PathLike[str],
          out_dir: str | os.PathLike[str], callbacks: Iterable[Callback] = (), resume: bool = True,
          tasks: Sequence[str] | None = None, stream_copy_dir: str | os.PathLike[str] | None = None,
          recipe: str = "paper", on_wait: Callable[[], None] | None = None) -> TrainResult:
    """Train a CVAE on a shard manifest; ``tasks`` (optional) must equal the dataset's list;
    ``recipe`` (the configuration's name) is recorded in the sidecar.
    ``stream_copy_dir``: where a streamed split's uncompressed copy lives (``train_cfg.stream_copy``;
    without a folder, streaming decodes the shards).

    The dataset version the manifest names is pinned while it trains (dataset/versions.py).
    One trainer per checkpoint: the folder's lock (``TRAIN_LOCK``) is held throughout; a second
    training of the same folder calls ``on_wait()``, waits, then resumes from the checkpoint the
    first one left (a finished training: no epoch to run, the same result)."""
    out = Path(out_dir)
    # the dataset version is pinned throughout: a build may publish a newer one, a gc waits
    with exclusive_lock(out / TRAIN_LOCK, on_wait), pinned(manifest_path) as version_manifest:
        return _train(model_cfg, loss_cfg, train_cfg, version_manifest, out, callbacks, resume, tasks,
                      stream_copy_dir, recipe)


def _train(model_cfg: ModelConfig, loss_cfg: LossConfig, train_cfg: TrainConfig, manifest_path: str | os.PathLike[str],
           out: Path, callbacks: Iterable[Callback], resume: bool, tasks: Sequence[str] | None,
           stream_copy_dir: str | os.PathLike[str] | None, recipe: str) -> TrainResult:
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(os.environ.get(THREADS_ENV) or train_cfg.threads))
    device = resolve_device(train_cfg.device)
    # the precision this machine runs (recorded as such in the sidecar and the resume fingerprint)
    train_cfg = replace(train_cfg, precision=resolve_precision(train_cfg.precision, device))
    cb = [getattr(c, "on_epoch_end", c) for c in callbacks]
    train_data, val_data = _open_splits(manifest_path, train_cfg, tasks, stream_copy_dir)
    model_cfg = _checked_model_config(model_cfg, train_data, manifest_path)
    check_pen_head(model_cfg, loss_cfg)
    model, averaged = _initial_model(model_cfg, train_cfg, train_data, device)
    scored = averaged if averaged is not None else model  # what validation scores and what is exported
    opt = make_optimizer(model, train_cfg)
    fk = TorchFK().to(device)
    fp = _fingerprint(model_cfg, loss_cfg, train_cfg, train_data.dataset_version)
    ckpt = out / CHECKPOINT
    state, best = _restore(ckpt, fp, model, opt, averaged) if resume and ckpt.exists() else (_fresh_state(fp), None)
    meta = {"model_config": config_dict(model_cfg), "loss_config": config_dict(loss_cfg),
            "train_config": config_dict(train_cfg), "tasks": train_data.tasks,
            "dataset_version": train_data.dataset_version, "code_version": __version__, "recipe": recipe}
    history = [EpochMetrics.from_dict(h) for h in state["history"]]
    per_epoch = len(train_data)
    total_steps = min(train_cfg.max_steps or math.inf, train_cfg.epochs * per_epoch)
    with _progress(train_cfg.progress, per_epoch) as bar:
        for epoch in range(state["epoch"] + 1, train_cfg.epochs + 1):
            step0 = (epoch - 1) * per_epoch  # every earlier epoch ran whole (the budget ends the loop)
            if state["stopped_early"] or step0 >= total_steps:
                break
            t0 = time.perf_counter()
            bar.start_epoch(epoch, train_cfg.epochs)
            train_parts, lr, n_seen = _train_epoch(model, opt, train_data, loss_cfg, train_cfg, fk, device, epoch,
                                                   step0, int(total_steps), bar, averaged)
            t_train = time.perf_counter() - t0
            if not math.isfinite(train_parts["total"]):  # before the checkpoint: the last one stays sound
                raise Diverged(f"{out.name}: the training diverged at epoch {epoch} (loss {train_parts['total']}); "
                               f"the checkpoint of epoch {epoch - 1} and the registry are as they were: lower the "
                               "learning rate or clip the gradients (train.loop)")
            val = _evaluate(scored, val_data, loss_cfg, fk, device, train_cfg.seed)
            step = min(step0 + per_epoch, int(total_steps))
            improved, best = _track_best(state, best, scored, val, train_cfg, epoch, step, out, meta,
                                         loss_cfg.pen_state_weight)
            m = EpochMetrics(epoch, train_parts, val, n_seen / t_train, time.perf_counter() - t0,
                             state["best_epoch"], state["best_val_loss"], improved, step, lr)
            history.append(m)
            state["history"].append(asdict(m))  # one entry an epoch (rebuilding the list each epoch is quadratic)
            patience_out = (step - state["best_step"] >= train_cfg.patience_steps if train_cfg.patience_steps
                            else state["bad_epochs"] >= train_cfg.patience)
            state.update(epoch=epoch, stopped_early=patience_out)
            save_checkpoint(ckpt, model, opt, state, best, averaged=averaged)
            bar.end_epoch(m)
            for c in cb:
                c(m)
    train_data.close()
    val_data.close()
    if best is not None:
        model.load_state_dict(best)  # keep the best weights (early stopping)
    return TrainResult(out, out / WEIGHTS, out / SIDECAR, ckpt, state["best_epoch"], state["best_val_loss"],
                       state["epoch"], state["stopped_early"], history, model_cfg, loss_cfg, train_cfg,
                       train_data.tasks, train_data.dataset_version, str(device), model, recipe)


def _open_splits(manifest_path: str | os.PathLike[str], train_cfg: TrainConfig, tasks: Sequence[str] | None,
                 stream_copy_dir: str | os.PathLike[str] | None) -> tuple[ShardBatches, ShardBatches]:
    """The training and validation splits as the loop reads them; ValueError when one is empty."""
    bs, rows = train_cfg.batch_size, train_cfg.block_rows
    copy_dir = stream_copy_dir if train_cfg.stream_copy else None
    train_data = ShardBatches(manifest_path, train_cfg.train_split, bs, block_rows=rows, preload=train_cfg.preload,
                              tasks=tasks, stream_copy=copy_dir)
    val_data = ShardBatches(manifest_path, train_cfg.val_split, bs, block_rows=rows, preload=train_cfg.preload,
                            tasks=train_data.tasks, stream_copy=copy_dir)
    if not train_data.n_samples or not val_data.n_samples:
        raise ValueError(f"{manifest_path}: {train_cfg.train_split} has {train_data.n_samples} and "
                         f"{train_cfg.val_split} {val_data.n_samples} trajectories; both need some")
    return train_data, val_data


def _checked_model_config(model_cfg: ModelConfig, data: ShardBatches, manifest_path: str | os.PathLike[str]
                          ) -> ModelConfig:
    """The model configuration with the dataset's task count; ValueError when it cannot fit the data."""
    model_cfg = replace(model_cfg, n_tasks=model_cfg.n_tasks or len(data.tasks))
    if model_cfg.n_tasks != len(data.tasks):
        raise ValueError(f"model n_tasks {model_cfg.n_tasks} != the dataset's {len(data.tasks)} tasks")
    if data.sample_shape != (model_cfg.n_steps, model_cfg.n_joints):
        raise ValueError(f"{manifest_path}: dataset samples are {data.sample_shape}, the model expects "
                         f"{(model_cfg.n_steps, model_cfg.n_joints)}")
    return model_cfg


def _initial_model(model_cfg: ModelConfig, train_cfg: TrainConfig, train_data: ShardBatches, device: torch.device
                   ) -> tuple[CVAE, CVAE | None]:
    """The seeded model with its fit statistics (and pca residual), and its moving average
    (``ema_decay`` > 0) or None."""
    random.seed(train_cfg.seed)
    np.random.seed(train_cfg.seed % 2**32)
    torch.manual_seed(train_cfg.seed)
    model = CVAE(model_cfg)
    if model_cfg.normalization != "limits" or model_cfg.residual != "none" or model_cfg.encoder_tip:
        linear = None
        if model_cfg.residual == "pca":
            baseline = fit_pca_on(train_data, model_cfg.latent)
            linear = (baseline.W.detach(), baseline.E.detach())
        model.fit_statistics(*split_moments(train_data), linear=linear)
    if model_cfg.encoder_subspace:
        task_mean_flat, (_, basis, _, _) = residual_components(train_data, model_cfg.encoder_subspace)
        model.fit_subspace(task_mean_flat, basis)
    model = model.to(device)
    return model, (copy.deepcopy(model).eval() if train_cfg.ema_decay > 0 else None)


def _fresh_state(fingerprint: str) -> dict[str, Any]:
    return {"fingerprint": fingerprint, "epoch": 0, "best_val_loss": float("inf"), "best_epoch": 0,
            "best_score": float("inf"), "best_step": 0, "bad_epochs": 0, "stopped_early": False, "history": []}


def _restore(ckpt: Path, fingerprint: str, model: CVAE, opt: torch.optim.Optimizer, averaged: CVAE | None
             ) -> tuple[dict[str, Any], dict[str, torch.Tensor] | None]:
    """(loop state, best weights) of the checkpoint, loaded into the model, optimiser and average;
    ValueError when it belongs to another configuration or dataset."""
    saved = read_checkpoint_state(ckpt)["fingerprint"]
    if saved != fingerprint:
        raise ValueError(f"{ckpt} belongs to another configuration or dataset (fingerprint "
                         f"{saved} != {fingerprint}); use another out_dir or resume=False")
    return load_checkpoint(ckpt, model, opt, averaged=averaged)


def _track_best(state: dict[str, Any], best: dict[str, torch.Tensor] | None, scored: CVAE, val: dict[str, float],
                train_cfg: TrainConfig, epoch: int, step: int, out: Path, meta: dict[str, Any],
                pen_state_weight: float = 0.0) -> tuple[bool, dict[str, torch.Tensor] | None]:
    """Early stopping's bookkeeping: on a better monitored score the weights are kept and saved.
    The val loss monitored leaves out a pen head's term: the head does not choose the epoch."""
    pen = pen_state_weight * val["pen_state"] if "pen_state" in val else 0.0
    score = val["tip_max"] if train_cfg.monitor == "val_tip_max" else val["total"] - pen
    if not score < state["best_score"] - train_cfg.min_delta:
        state["bad_epochs"] += 1
        return False, best
    state.update(best_val_loss=val["total"], best_score=score, best_epoch=epoch, best_step=step, bad_epochs=0)
    best = {k: v.detach().clone() for k, v in scored.state_dict().items()}
    save_weights(out, best, {**meta, "epoch": epoch, "step": step, "val_loss": val["total"], "val": val})
    return True, best


def _train_epoch(model: CVAE, opt: torch.optim.Optimizer, data: ShardBatches, loss_cfg: LossConfig,
                 train_cfg: TrainConfig, fk: TorchFK, device: torch.device, epoch: int, step0: int, total_steps: int,
                 bar: "_progress", averaged: CVAE | None = None) -> tuple[dict[str, float], float, int]:
    """One pass over the training split (cut at the step budget); batch order and noise from
    (seed, epoch) alone, learning rate and KL scale from the step; ``averaged`` follows the
    weights after every step (ema_update). Returns (loss-part means, last learning rate, samples seen)."""
    model.train()
    gen = torch.Generator(device).manual_seed(seed_int(train_cfg.seed, epoch))
    sums = _Sums()
    scale = model.loss_fit_scale()
    lr = float("nan")
    for i, (x, label) in enumerate(data.epoch(train_cfg.seed, epoch)):
        step = step0 + i
        if step >= total_steps:
            break
        lr, kl_scale = schedule(train_cfg, loss_cfg, step, total_steps)
        step_loss = loss_cfg if loss_cfg.tip_temperature_start <= 0 else \
            replace(loss_cfg, tip_temperature=tip_temperature_at(loss_cfg, step, total_steps))
        for group in opt.param_groups:
            group["lr"] = lr
        x, label = x.to(device, non_blocking=True), label.to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=train_cfg.precision == "bfloat16"):
            if train_cfg.input_noise > 0 and train_cfg.input_noise_encoder_only:
                x, label, x_hat, pen, mu, logvar = _forward_noisy_encoder_only(model, x, label, train_cfg, gen)
            else:
                x_in = corrupt(x, train_cfg, gen) if train_cfg.input_noise > 0 else x
                x_hat, pen, mu, logvar = model.forward_with_pen(x_in, label, generator=gen)  # the target stays the clean x
        # the loss in float32 (the pen tip's FK above all): x_hat, mu and logvar leave the model at
        # its weights' precision (cvae.py _full_precision); the pen head's logits are autocast's
        pen = None if pen is None else pen.float()
        parts = cvae_loss(step_loss, x_hat, x, mu, logvar, fk, kl_scale=kl_scale, fit_scale=scale,
                          prior=model.prior(model.one_hot(label)), pen_logit=pen)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        if train_cfg.grad_clip > 0:  # the pen head apart: its gradients must not rescale the joints'
            for group in _clip_groups(model):
                torch.nn.utils.clip_grad_norm_(group, train_cfg.grad_clip)
        opt.step()
        if averaged is not None:
            ema_update(averaged, model, train_cfg.ema_decay, step)
        sums.add(parts, len(x))
        bar.advance(parts["total"])
    return sums.means(), lr, sums.n


def _clip_groups(model: torch.nn.Module) -> list[list[torch.nn.Parameter]]:
    """The parameters clipped together: all of them, or, with a pen head (cvae.py), the head's
    apart from the rest, so that the joints train as without it."""
    head = getattr(model, "pen_decoder", None)
    if head is None:
        return [list(model.parameters())]
    mine = {id(p) for p in head.parameters()}
    return [[p for p in model.parameters() if id(p) not in mine], list(head.parameters())]


def corrupt(x: torch.Tensor, cfg: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    """The denoising criterion's encoder input (Im et al. 2017; config.TrainConfig.input_noise):
    a fraction of the trajectories get Gaussian or uniform noise (half each by default), at a level
    log-uniform in [input_noise_min, input_noise_max] (variance, peak), as the evaluation
    perturbs a command (evaluation/study.py ``perturb``); the rest stay clean."""
    return corrupt_with_mask(x, cfg, gen)[0]


class _Decode(nn.Module):
    """The model's decoder as a module's forward, for torch.func.functional_call."""

    def __init__(self, model: CVAE):
        super().__init__()
        self.model = model

    def forward(self, z: torch.Tensor, y: torch.Tensor, noise: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        return self.model.decode_with_pen(z, y, noise)


def _forward_noisy_encoder_only(model: CVAE, x: torch.Tensor, label: torch.Tensor, cfg: TrainConfig,
                                gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    """``forward_with_pen`` under ``input_noise_encoder_only``: the batch reordered clean rows
    first, the noisy rows decoded by the same weights detached, so their loss reaches the
    encoder through z and not the decoder's weights. Returns (x, label, x_hat, pen, mu, logvar),
    x and label in the new order (the loss is a mean over rows: the order does not change it)."""
    x_in, noisy = corrupt_with_mask(x, cfg, gen)
    order = torch.argsort(noisy.to(torch.int8), stable=True)
    n_clean = int((~noisy).sum())
    x, x_in, label = x[order], x_in[order], label[order]
    y = model.one_hot(label)
    mu, logvar = model.encode(x_in, y)
    z = model.reparameterize(mu, logvar, gen)
    noise = model.input_noise(x_in)
    x_clean, pen_clean = model.decode_with_pen(z[:n_clean], y[:n_clean], None if noise is None else noise[:n_clean])
    frozen = {f"model.{k}": v.detach() for k, v in model.named_parameters()}
    x_noisy, pen_noisy = functional_call(_Decode(model), frozen,
                                         (z[n_clean:], y[n_clean:], None if noise is None else noise[n_clean:]),
                                         strict=False)
    x_hat = torch.cat([x_clean, x_noisy])
    pen = None if pen_clean is None else torch.cat([pen_clean, pen_noisy])
    return x, label, x_hat, pen, mu, logvar


def corrupt_with_mask(x: torch.Tensor, cfg: TrainConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`corrupt` and which rows it made noisy (B,) bool."""
    b = len(x)
    u = torch.rand((b, 3), generator=gen, device=x.device, dtype=x.dtype)
    lo, hi = math.log(cfg.input_noise_min), math.log(cfg.input_noise_max)
    level = torch.exp(lo + (hi - lo) * u[:, 1])
    gaussian = u[:, 2] < cfg.input_noise_gaussian
    noisy = u[:, 0] < cfg.input_noise
    scale = torch.where(gaussian, level.sqrt(), level) * noisy
    normal = torch.randn(x.shape, generator=gen, device=x.device, dtype=x.dtype)
    flat = 2 * torch.rand(x.shape, generator=gen, device=x.device, dtype=x.dtype) - 1
    return x + scale[:, None, None] * torch.where(gaussian[:, None, None], normal, flat), noisy


@torch.no_grad()
def ema_update(averaged: torch.nn.Module, model: torch.nn.Module, decay: float, step: int) -> None:
    """averaged <- d averaged + (1 - d) model, d = min(decay, (1 + step) / (10 + step)): the
    warm-up of TensorFlow's ExponentialMovingAverage (num_updates), so that early averages are
    not dominated by the initial weights. Buffers (fit statistics) are constants, not averaged."""
    d = min(decay, (1 + step) / (10 + step))
    for a, p in zip(averaged.parameters(), model.parameters()):
        a.lerp_(p.detach(), 1 - d)


class _Sums:
    """Sample-weighted sums of the loss parts over an epoch."""

    def __init__(self) -> None:
        self.n, self.s = 0, None  # on the device: no host sync per batch

    def add(self, parts: dict[str, torch.Tensor], n: int) -> None:
        v = torch.stack([parts[k].detach().float() for k in PARTS]) * n
        self.s = v if self.s is None else self.s + v
        self.n += n

    def means(self) -> dict[str, float]:
        """The means; a part the loss did not compute (task_space, tip_smax: NaN) is left out."""
        values = (self.s / max(self.n, 1)).tolist() if self.s is not None else [float("nan")] * len(PARTS)
        return {k: v for k, v in zip(PARTS, values) if not (k in OPTIONAL_PARTS and math.isnan(v))}


def evaluate_split(model: CVAE, manifest_path: str | os.PathLike[str], loss_cfg: LossConfig, split: str = "val",
                   batch_size: int = 64, seed: int = 0) -> dict[str, float]:
    """Loss parts of a trained model on one split of a dataset, with the same fixed noise as the
    loop's validation (two models scored here are compared on equal terms)."""
    device = next(model.parameters()).device
    with ShardBatches(manifest_path, split, batch_size, tasks=None) as data:
        return _evaluate(model, data, loss_cfg, TorchFK().to(device), device, seed)


@torch.no_grad()
def _evaluate(model: CVAE, data: ShardBatches, loss_cfg: LossConfig, fk: TorchFK, device: torch.device,
              seed: int) -> dict[str, float]:
    """Loss parts on a split, in file order, with fixed noise (comparable across epochs)."""
    model.eval()
    gen = torch.Generator(device).manual_seed(seed_int(seed, "val"))
    sums = _Sums()
    scale = model.loss_fit_scale()
    tip_max, tip_mean, mus = [], [], []
    for x, label in data.epoch(seed, 0, shuffle=False):
        x, label = x.to(device), label.to(device)
        x_hat, pen, mu, logvar = model.forward_with_pen(x, label, generator=gen)
        sums.add(cvae_loss(loss_cfg, x_hat, x, mu, logvar, fk, with_task_space=True, fit_scale=scale,
                           prior=model.prior(model.one_hot(label)), pen_logit=pen), len(x))
        d = fk.tip_distances(model.decode(mu, model.one_hot(label), model.input_noise(x)), x)  # (B, L), m
        tip_max.append(d.amax(dim=1))
        tip_mean.append(d.mean(dim=1))
        mus.append(mu)
    out = sums.means()
    mu_all = torch.cat(mus)
    out.update(tip_max=float(torch.cat(tip_max).mean()), tip_mean=float(torch.cat(tip_mean).mean()),
               active_units=float((mu_all.var(dim=0) > 0.01).sum()) if len(mu_all) > 1 else float("nan"))
    return out


class _progress:
    """A rich progress bar on stderr (one task per epoch), or nothing when disabled."""

    def __init__(self, enabled: bool, batches: int):
        self.enabled, self.batches, self.bar, self.task = enabled, batches, None, None

    def __enter__(self) -> "_progress":
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                TimeRemainingColumn(), TextColumn("{task.fields[info]}"),
                                console=Console(stderr=True), transient=False)
            self.bar.__enter__()
        return self

    def start_epoch(self, epoch: int, epochs: int) -> None:
        if self.bar is not None:
            self.task = self.bar.add_task(f"epoch {epoch}/{epochs}", total=self.batches, info="")

    def advance(self, loss: torch.Tensor) -> None:
        if self.bar is not None:  # .item() (a device sync) only when shown
            self.bar.update(self.task, advance=1, info=f"loss {loss.item():.2f}")

    def end_epoch(self, m: EpochMetrics) -> None:
        if self.bar is not None:
            self.bar.update(self.task, info=f"train {m.train['total']:.2f} val {m.val['total']:.2f} "
                                            f"tip max {1000 * m.val['tip_max']:.1f} mm, KL {m.val['kl']:.1f}, "
                                            f"{m.val['active_units']:.0f} units, {m.samples_per_s:.0f}/s")

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.__exit__(*exc)
