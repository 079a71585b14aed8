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
"""

from __future__ import annotations

import torch
from torch import Tensor

from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.torch_fk import TorchFK


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """Closed-form KL(N(mu, s^2) || N(0, I)) summed over the latent, averaged over the batch."""
    return (-0.5 * (1 + logvar - mu.square() - logvar.exp()).sum(dim=1)).mean()


def cvae_loss(cfg: LossConfig, x_hat: Tensor, x: Tensor, mu: Tensor, logvar: Tensor,
              fk: TorchFK | None = None, with_task_space: bool | None = None) -> dict[str, Tensor]:
    """Loss parts {recon, mae, kl, task_space, total} (module docstring for the reductions).

    ``task_space`` is computed when the kind is "task-space" (then it enters ``total``), or
    when ``with_task_space`` asks for it as a metric (e.g. on validation); NaN otherwise."""
    abs_err = (x_hat - x).abs()
    recon = abs_err.sum(dim=(1, 2)).mean()
    kl = kl_divergence(mu, logvar)
    total = recon + cfg.kl_weight * kl
    use_ts = cfg.kind == "task-space"
    if use_ts or with_task_space:
        if fk is None:
            raise ValueError("the task-space term needs a TorchFK")
        ts = fk.tip_distance(x_hat, x)
        if use_ts:
            total = total + cfg.task_space_weight * ts
    else:
        ts = torch.full((), float("nan"), device=x.device)
    return {"recon": recon, "mae": abs_err.mean().detach(), "kl": kl, "task_space": ts, "total": total}
