"""CVAE losses: the paper's MAE + KL (eqs. 1-3) and the task-space option (SPEC 6).

Reduction (the paper's eq. 1 divides by N, "the total number of data pairs"):

- ``recon`` = sum over the 512 x 7 elements of |x_hat - x|, averaged over the batch; i.e. the
  per-element MAE times 3584 (``mae`` is reported too). Summing over a trajectory's elements
  and over the latent (KL) keeps the two terms of the ELBO on the same per-trajectory scale; a
  per-element mean against a latent-summed KL would weight the KL 3584x more and collapse
  the posterior.
- ``kl`` = KL(q(z | x, y) || N(0, I)) in closed form, -1/2 sum_k (1 + log s^2 - mu^2 - s^2),
  summed over the latent, averaged over the batch (eq. 2).
- ``task_space`` = mean over batch and steps of |FK(x_hat) - FK(x)| (pen tip, metres), both
  de-normalised with the paper's joint limits. The paper notes joints near the base move the
  tip most yet count equally in the MAE; this term weighs errors by their effect on the tip.

``total = recon + kl_weight * kl [+ task_space_weight * task_space]`` (eq. 3 with weights; the
task-space term only for ``kind == "task-space"``).

Against posterior collapse (config.py): ``kl_scale`` (the training loop's KL warm-up, 0 -> 1)
multiplies the KL weight, and with ``free_bits`` > 0 the KL that enters ``total`` is
sum_k max(free_bits, KL_k), KL_k the batch-mean KL of unit k (Kingma et al. 2016, eq. 15);
``kl`` is always the plain KL. ``fit_scale`` (a model fitted on dataset-standardised joints,
cvae.py) divides the errors of ``recon`` per joint, so the loss is taken in the model's fit
space; ``mae`` stays in the shards' units, comparable across models.

Aimed at the max-over-path metric (Table 2's path accuracy): with ``tip_weight`` > 0,
``tip_smax`` = mean over the batch of t log(mean_steps exp(d / t)), the smooth maximum over the
path of the pen-tip distance d (m) at temperature t = ``tip_temperature`` (the mean as t grows,
the max as t -> 0), enters ``total`` with that weight (per metre).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.torch_fk import TorchFK


def kl_per_unit(mu: Tensor, logvar: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Closed-form KL(N(mu, s^2) || p) of each latent unit, averaged over the batch: (k,). p is
    N(0, I), or N(m, v) for ``prior`` = (m, log v) (a learned conditional prior):
    1/2 (log v - log s^2 + (s^2 + (mu - m)^2) / v - 1)."""
    if prior is None:
        return (-0.5 * (1 + logvar - mu.square() - logvar.exp())).mean(dim=0)
    m, log_v = prior
    return (0.5 * (log_v - logvar + (logvar.exp() + (mu - m).square()) / log_v.exp() - 1)).mean(dim=0)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """Closed-form KL(N(mu, s^2) || N(0, I)) summed over the latent, averaged over the batch."""
    return kl_per_unit(mu, logvar).sum()


def cvae_loss(cfg: LossConfig, x_hat: Tensor, x: Tensor, mu: Tensor, logvar: Tensor,
              fk: TorchFK | None = None, with_task_space: bool | None = None, kl_scale: float = 1.0,
              fit_scale: Tensor | None = None, prior: tuple[Tensor, Tensor] | None = None) -> dict[str, Tensor]:
    """Loss parts {recon, mae, kl, task_space, total} (module docstring for the reductions).

    ``task_space`` is computed when the kind is "task-space" (then it enters ``total``), or
    when ``with_task_space`` asks for it as a metric (e.g. on validation); NaN otherwise."""
    abs_err = (x_hat - x).abs()
    recon = (abs_err if fit_scale is None else abs_err / fit_scale).sum(dim=(1, 2)).mean()
    kl_k = kl_per_unit(mu, logvar, prior)
    kl = kl_k.sum()
    kl_term = kl_k.clamp_min(cfg.free_bits).sum() if cfg.free_bits > 0 else kl
    total = recon + (cfg.kl_weight * kl_scale) * kl_term
    use_ts = cfg.kind == "task-space"
    nan = torch.full((), float("nan"), device=x.device)
    ts, smax = nan, nan
    if use_ts or with_task_space or cfg.tip_weight > 0:
        if fk is None:
            raise ValueError("the task-space and tip terms need a TorchFK")
        d = fk.tip_distances(x_hat, x)  # (B, L), m
        ts = d.mean()
        if use_ts:
            total = total + cfg.task_space_weight * ts
        if cfg.tip_weight > 0:
            t = cfg.tip_temperature
            smax = (t * (torch.logsumexp(d / t, dim=1) - math.log(d.shape[1]))).mean()
            total = total + cfg.tip_weight * smax
    return {"recon": recon, "mae": abs_err.mean().detach(), "kl": kl, "task_space": ts, "tip_smax": smax,
            "total": total}
