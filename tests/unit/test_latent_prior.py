"""The latent diffusion prior (model/latent_prior.py) on codes whose density is known."""

from __future__ import annotations

import pytest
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


def test_the_parzen_prior_draws_around_its_tasks_codes_at_its_bandwidth_and_reads_back(tmp_path):
    from trajectory_lib.model import latent_prior

    means = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 50.0]])
    labels = torch.tensor([0, 0, 1])
    prior = latent_prior.ParzenPrior(means, labels, bandwidth=0.5)
    prior.info = {"format": latent_prior.FORMAT, "kind": "parzen", "config": {"bandwidth_scale": 1.0}, "tasks": ["a", "b"]}
    z = prior.sample(torch.tensor([0] * 2000 + [1] * 500), torch.Generator().manual_seed(0))
    z0, z1 = z[:2000], z[2000:]
    nearest = torch.cdist(z0, means[:2]).min(1).values
    assert (nearest < 2.5).all() and 0.4 < (z0[:, 0] > 5).float().mean() < 0.6  # both codes of task 0
    assert (z1 - means[2]).std(0).sub(0.5).abs().max() < 0.05  # N(mu, r^2 I) around task 1's one code
    back = latent_prior.load(latent_prior.save(prior, tmp_path / "p"))
    g = torch.Generator().manual_seed(3)
    assert torch.equal(back.sample(torch.tensor([1, 0]), g), prior.sample(torch.tensor([1, 0]), torch.Generator().manual_seed(3)))


def test_the_parzen_bandwidth_is_each_tasks_code_spacing_and_an_old_fixed_width_prior_still_loads(tmp_path):
    """code_spacing by an identity: codes h apart on a line in k dimensions are h from their
    nearest neighbour, h / sqrt(k) per dimension; a task with one code takes the others' (lower) median;
    a prior saved with one fixed width (before per-task widths) samples at that width."""
    from safetensors.torch import load_file, save_file

    from trajectory_lib.model import latent_prior

    k = 4
    line = torch.zeros((10, k))
    line[:, 0] = torch.arange(10.0)
    means = torch.cat([0.5 * line, 2.0 * line, torch.zeros((1, k))])
    labels = torch.tensor([0] * 10 + [1] * 10 + [2])
    assert latent_prior.code_spacing(means[:10]) == pytest.approx(0.5 / k ** 0.5)
    widths = latent_prior.spacing_bandwidths(means, labels, scale=2.0)
    assert widths.tolist() == pytest.approx([2 * 0.25, 2 * 1.0, 2 * 0.25])  # task 2: the others' (lower) median
    prior = latent_prior.ParzenPrior(means, labels, widths)
    z = prior.sample(torch.tensor([1] * 4000), torch.Generator().manual_seed(0))
    picked = means[10:20][torch.cdist(z, means[10:20]).argmin(1)]
    assert (z - picked)[:, 1:].std().item() == pytest.approx(2.0, rel=0.05)  # task 1's own width
    # an old prior folder: one width in its sidecar, no per-task buffer
    prior.info = {"format": latent_prior.FORMAT, "kind": "parzen", "config": {"bandwidth": 0.3}, "tasks": ["a", "b", "c"]}
    folder = latent_prior.save(prior, tmp_path / "old")
    state = load_file(folder / latent_prior.WEIGHTS)
    del state["bandwidths"]
    save_file(state, folder / latent_prior.WEIGHTS)
    old = latent_prior.load(folder)
    assert old.bandwidths.tolist() == pytest.approx([0.3] * 3)
