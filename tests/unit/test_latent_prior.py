"""The latent diffusion prior (model/latent_prior.py) on codes whose density is known."""

from __future__ import annotations

import torch

from trajectory_lib.model.latent_prior import DiffusionConfig, LatentDiffusion, _cosine_alpha_bar


def test_the_noise_schedule_runs_from_data_to_noise():
    ab = _cosine_alpha_bar(1000)
    assert ab[0] > 0.999 and ab[-1] < 1e-4 and bool((ab[1:] <= ab[:-1]).all())


def test_samples_land_on_their_tasks_clusters_and_not_between():
    """Task 0: two tight clusters at (+-3, 0); task 1: one at (0, 3). A single Gaussian per task
    would put task 0's mass between its clusters, where no code is."""
    g = torch.Generator().manual_seed(0)
    n = 800
    sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    task0 = torch.stack([3 * sign, torch.zeros(n)], 1) + 0.15 * torch.randn((n, 2), generator=g)
    task1 = torch.tensor([0.0, 3.0]) + 0.15 * torch.randn((n, 2), generator=g)
    codes = torch.cat([task0, task1])
    labels = torch.cat([torch.zeros(n), torch.ones(n)]).long()
    prior = LatentDiffusion(2, 2, DiffusionConfig(width=64, depth=3, train_steps=800, learning_rate=3e-3, sample_steps=50))
    prior.fit(codes, labels)
    gen = torch.Generator().manual_seed(1)
    z0 = prior.sample(torch.zeros(400, dtype=torch.long), gen)
    z1 = prior.sample(torch.ones(400, dtype=torch.long), gen)
    near0 = ((z0 - torch.tensor([3.0, 0.0])).norm(dim=1) < 1) | ((z0 + torch.tensor([3.0, 0.0])).norm(dim=1) < 1)
    assert near0.float().mean() > 0.85
    assert 0.3 < (z0[:, 0] > 0).float().mean() < 0.7  # both clusters
    assert ((z1 - torch.tensor([0.0, 3.0])).norm(dim=1) < 1).float().mean() > 0.85
    assert (z0.norm(dim=1) < 1.5).float().mean() < 0.05  # the hole between task 0's clusters stays empty
