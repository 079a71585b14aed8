"""Semi-amortized inference: refine the encoder's posterior mean per datum at evaluation.

The encoder q(z | x, y) is one network for every drawing, so its mean is a fast guess, not the
best code for a given drawing: the *amortization gap* (Cremer et al. 2018, "Inference
Suboptimality in Variational Autoencoders"). Semi-amortized VAEs (Kim et al. 2018) start from
the encoder's output and take gradient steps on the datum's own objective. Here:

    mu* = argmin over mu of  L(decode(mu, y), x) + kl_weight KL(N(mu, s^2) || p(z | y))

starting at the encoder's mu, with ``steps`` Adam steps at ``learning_rate`` (latent units); each
datum gets the code of its best step (0, the encoder's mean, included), not its last: Adam's
steps do not descend monotonically, and a step size too large for one drawing cannot leave it
worse than the encoder did.
``L`` and the weights are the model's own training loss (losses.cvae_loss with the recipe's
LossConfig: the fit-space MAE, the smooth-max tip term, the task-space term where the recipe
has them; free bits off, a training device), s^2 the encoder's variance, which stays as it is.
The decoder and the encoder are unchanged; only the code moves, and it sees exactly what the
encoder saw (the perturbed input under the noise studies): under noise it fits the noise, and
the evaluation reports it as that, not as denoising. Adam's moments are per element, so
each datum's steps do not depend on the others in its batch.

Measured on quickdraw-large (docs/experiments.md, point 16): Model 64's Table 2 path accuracy
falls 3.05 -> 2.55 cm on test command paths with 100 steps, 2.72 -> 2.41 on train ones: the
encoder, not the decoder, loses most of the accuracy on unseen drawings.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.losses import cvae_loss
from trajectory_lib.model.torch_fk import TorchFK


@dataclass(frozen=True)
class Refinement:
    steps: int = 100  # Adam steps on each datum's code (0 = the encoder's mean as it is)
    # latent units per step, about; on val at 100 steps 0.02 / 0.05 / 0.1 give 2.54 / 2.52 / 2.51 cm
    # (docs/experiments.md point 16): 0.05, the middle of a flat optimum
    learning_rate: float = 0.05


def refine_posterior(model: torch.nn.Module, x: Tensor, y: Tensor, loss_cfg: LossConfig, refinement: Refinement,
                     fk: TorchFK | None = None) -> tuple[Tensor, Tensor]:
    """(mu*, logvar) for normalised trajectories x (B, L, 7) and one-hot y (B, T): the encoder's
    posterior with its mean refined, each datum's best step (module docstring). The model's
    weights get no gradient."""
    with torch.no_grad():
        mu, logvar = model.encode(x, y)
        prior = model.prior(y)
        noise = model.input_noise(x)  # what the decoder reads of x besides the code
    if refinement.steps == 0:
        return mu, logvar
    cfg = replace(loss_cfg, free_bits=0.0)
    fk = fk or TorchFK().to(x.device)
    z = mu.clone().requires_grad_(True)
    best_z, best = mu.clone(), torch.full((len(mu),), float("inf"), dtype=mu.dtype, device=mu.device)
    opt = torch.optim.Adam([z], lr=refinement.learning_rate)
    with torch.enable_grad():
        for step in range(refinement.steps + 1):  # the objective at steps 0 (the encoder's) .. steps
            parts = cvae_loss(cfg, model.decode(z, y, noise), x, z, logvar, fk=fk,
                              fit_scale=model.loss_fit_scale(), prior=prior)
            each = parts["total_each"].detach()
            better = each < best  # NaN never is: a diverged code keeps its best finite step
            best = torch.where(better, each, best)
            best_z[better] = z.detach()[better]
            if step == refinement.steps:
                break
            # the batch mean times B: each datum's own objective, summed; autograd.grad, not
            # backward, so that no weight gets a .grad
            (z.grad,) = torch.autograd.grad(parts["total"] * len(z), z)
            opt.step()
    return best_z, logvar
