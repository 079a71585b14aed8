"""What the CVAE's encoder reads besides the joints and the label: fixed, weight-free transforms
of its input (cvae.py ``encode``; each an option of config.ModelConfig, off by default).

- ``smoothed``: a low-pass over time by a normalised Gaussian (``encoder_smoothing``; an
  anti-aliasing filter before strided convolutions, Zhang 2019);
- ``noise_level`` / ``noise_code`` / ``noise_channels``: each joint's noise standard deviation, estimated by the
  median absolute second difference (the MAD estimate of Donoho & Johnstone 1994,
  ``encoder_noise_level``);
- ``projected``: the command projected onto the train residuals' leading principal directions
  around its task's mean (a PCA denoiser, ``encoder_subspace``).

All take and return (B, L, J) step-major tensors; the noise and the projection work in the
shards' units, where the evaluation adds its noise.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

MAD_TO_SIGMA = 1.0 / (0.6745 * 6 ** 0.5)  # a second difference of white noise has std sqrt(6) sigma
# noise_channels = (ln(sigma + NOISE_FLOOR) - ln(NOISE_CENTRE)) / NOISE_SPREAD, sigma in the shards'
# units: clean commands (sigma 0, at the floor) read -1.5, the paper's Gaussian (0.1) +1.5
NOISE_FLOOR, NOISE_CENTRE, NOISE_SPREAD = 1e-5, 1e-3, 3.0


def gaussian_kernel(sigma: float) -> Tensor:
    """A normalised Gaussian of standard deviation ``sigma`` steps, cut at 3 sigma (odd length)."""
    half = max(1, int(np.ceil(3 * sigma)))
    t = torch.arange(-half, half + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * (t / sigma) ** 2)
    return (w / w.sum()).float()


def smoothed(u: Tensor, kernel: Tensor) -> Tensor:
    """u (B, L, J) low-passed over time by ``kernel``, each joint alone, the ends repeated."""
    w = kernel.to(u.dtype)
    half = (len(w) - 1) // 2
    v = nn.functional.pad(u.transpose(1, 2), (half, half), mode="replicate")  # (B, J, L + 2 half)
    j = u.shape[2]
    return nn.functional.conv1d(v, w.expand(j, 1, -1), groups=j).transpose(1, 2)


def noise_level(x: Tensor) -> Tensor:
    """x (B, L, J) -> (B, J): each joint's noise standard deviation, estimated robustly as
    median |second difference| / (0.6745 sqrt 6). A resampled command is piecewise linear, its
    second differences 0 but at its corners; white noise's are sqrt(6) sigma, so the median reads
    the noise."""
    d2 = x[:, 2:] - 2 * x[:, 1:-1] + x[:, :-2]
    return d2.abs().median(dim=1).values * MAD_TO_SIGMA


@torch.no_grad()  # an input feature, like the label
def noise_code(sigma: Tensor) -> Tensor:
    """Noise levels sigma (B, J), the shards' units -> their logs scaled to about [-1.5, 1.5] (B, J)."""
    return (torch.log(sigma + NOISE_FLOOR) - np.log(NOISE_CENTRE)) / NOISE_SPREAD


@torch.no_grad()
def noise_channels(x: Tensor, sigma: Tensor | None = None) -> Tensor:
    """:func:`noise_code` of x (B, L, J), constant over time: (B, L, J). ``sigma``:
    ``noise_level(x)`` when the caller has it already."""
    c = noise_code(noise_level(x) if sigma is None else sigma)
    return c[:, None, :].expand(-1, x.shape[1], -1)


def projected(x: Tensor, y: Tensor, task_mean: Tensor, basis: Tensor) -> Tensor:
    """m_y + (x - m_y) U U^T for x (B, L, J), one-hot y (B, T), the task means (T, D) and an
    orthonormal basis U (D, m), D = L J step-major."""
    m = y @ task_mean.to(x.dtype)
    r = x.reshape(len(x), -1) - m
    U = basis.to(x.dtype)
    return (m + (r @ U) @ U.t()).view_as(x)
