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

Aimed at what a drawing is recognised by (issue 32): with ``stroke_weight`` > 0, ``stroke`` =
mean over the batch of the mean pen-tip distance over the target's pen-down steps (its tip
within ``stroke_height`` of its lowest tip: on a horizontal canvas, the surface), so the strokes
count by their length, not the transits that dominate the max, enters ``total`` with that weight.
With ``pen_weight`` > 0, ``pen`` = mean over batch and steps of a hinge on the decoded tip height:
on the target's pen-down steps the height above ``pen_down_below``, on its pen-up steps (at least
``pen_up_from`` above the surface) the depth below ``pen_up_above``. The pen's height is
two-valued (on the board, or 30 mm over it) and an L1 fit blurs short strokes into hovering:
generation's repair reads the pen state from the height (12 / 18 mm), so a blurred leg of an
ant is never drawn, and a sunken transit draws a line (docs/experiments.md point 19).
With a pen head (model.pen_head) and ``pen_state_weight`` > 0, ``pen_state`` = mean over the
batch of the binary cross-entropy of the head's pen-down logits against the target's pen-down
steps (as for ``stroke``), summed over the steps: the pen state is learnt as a bit, not read
from a blurred height.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.torch_fk import TorchFK


def kl_elements(mu: Tensor, logvar: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """Closed-form KL(N(mu, s^2) || p) of each datum and latent unit: (B, k). p is N(0, I), or
    N(m, v) for ``prior`` = (m, log v) (a learned conditional prior):
    1/2 (log v - log s^2 + (s^2 + (mu - m)^2) / v - 1)."""
    if prior is None:
        return -0.5 * (1 + logvar - mu.square() - logvar.exp())
    m, log_v = prior
    return 0.5 * (log_v - logvar + (logvar.exp() + (mu - m).square()) / log_v.exp() - 1)


def kl_per_unit(mu: Tensor, logvar: Tensor, prior: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """The KL of each latent unit averaged over the batch: (k,) (kl_elements)."""
    return kl_elements(mu, logvar, prior).mean(dim=0)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """Closed-form KL(N(mu, s^2) || N(0, I)) summed over the latent, averaged over the batch."""
    return kl_per_unit(mu, logvar).sum()


def cvae_loss(cfg: LossConfig, x_hat: Tensor, x: Tensor, mu: Tensor, logvar: Tensor,
              fk: TorchFK | None = None, with_task_space: bool | None = None, kl_scale: float = 1.0,
              fit_scale: Tensor | None = None, prior: tuple[Tensor, Tensor] | None = None,
              pen_logit: Tensor | None = None) -> dict[str, Tensor]:
    """Loss parts {recon, mae, kl, task_space, tip_smax, stroke, pen, pen_state, total, total_each} (module docstring for
    the reductions). ``total_each`` (B,) is each datum's own objective with the plain KL (free bits
    act on batch means, so without them ``total`` is its mean): what a per-datum search minimises.

    ``task_space`` is computed when the kind is "task-space" (then it enters ``total``), or
    when ``with_task_space`` asks for it as a metric (e.g. on validation); NaN otherwise."""
    abs_err = (x_hat - x).abs()
    recon_each = (abs_err if fit_scale is None else abs_err / fit_scale).sum(dim=(1, 2))
    kl_each_unit = kl_elements(mu, logvar, prior)
    kl_k = kl_each_unit.mean(dim=0)
    kl = kl_k.sum()
    kl_term = kl_k.clamp_min(cfg.free_bits).sum() if cfg.free_bits > 0 else kl
    weight = cfg.kl_weight * kl_scale
    total = recon_each.mean() + weight * kl_term
    total_each = recon_each + weight * kl_each_unit.sum(dim=1)
    use_ts = cfg.kind == "task-space"
    nan = torch.full((), float("nan"), device=x.device)
    ts, smax = nan, nan
    strokes, pen, pen_state = nan, nan, nan
    wants_pen_state = pen_logit is not None and cfg.pen_state_weight > 0
    if use_ts or with_task_space or cfg.tip_weight > 0 or cfg.stroke_weight > 0 or cfg.pen_weight > 0 \
            or wants_pen_state:
        if fk is None:
            raise ValueError("the task-space, tip, stroke and pen terms need a TorchFK")
        d, height, height_hat = fk.tip_distances_and_heights(x_hat, x)  # (B, L), m
        if cfg.stroke_weight > 0 or cfg.pen_weight > 0 or wants_pen_state:  # off the hot path when all are off
            surface = height.amin(dim=1, keepdim=True)  # the lowest target tip: on a horizontal canvas, the surface
            down = (height <= surface + cfg.stroke_height).to(d.dtype)
        if cfg.stroke_weight > 0:
            stroke_each = (d * down).sum(dim=1) / down.sum(dim=1)  # never empty: the lowest step is down
            strokes = stroke_each.mean()
            total = total + cfg.stroke_weight * strokes
            total_each = total_each + cfg.stroke_weight * stroke_each
        if cfg.pen_weight > 0:
            up = (height >= surface + cfg.pen_up_from).to(d.dtype)
            over = (height_hat - surface - cfg.pen_down_below).clamp_min(0) * down  # ink missed
            under = (surface + cfg.pen_up_above - height_hat).clamp_min(0) * up  # ink drawn on a transit
            pen_each = (over + under).mean(dim=1)
            pen = pen_each.mean()
            total = total + cfg.pen_weight * pen
            total_each = total_each + cfg.pen_weight * pen_each
        if wants_pen_state:
            bce = torch.nn.functional.binary_cross_entropy_with_logits(pen_logit, down, reduction="none")
            pen_state_each = bce.sum(dim=1)
            pen_state = pen_state_each.mean()
            total = total + cfg.pen_state_weight * pen_state
            total_each = total_each + cfg.pen_state_weight * pen_state_each
        ts = d.mean()
        if use_ts:
            total = total + cfg.task_space_weight * ts
            total_each = total_each + cfg.task_space_weight * d.mean(dim=1)
        if cfg.tip_weight > 0:
            t = cfg.tip_temperature
            smax_each = t * (torch.logsumexp(d / t, dim=1) - math.log(d.shape[1]))
            smax = smax_each.mean()
            total = total + cfg.tip_weight * smax
            total_each = total_each + cfg.tip_weight * smax_each
    return {"recon": recon_each.mean(), "mae": abs_err.mean().detach(), "kl": kl, "task_space": ts,
            "tip_smax": smax, "stroke": strokes, "pen": pen, "pen_state": pen_state, "total": total,
            "total_each": total_each}
