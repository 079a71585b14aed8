"""The default recipe learns its command (issue 20): a tiny overfit on real trajectories, the paper's
recipe beside it, the step budget and resume, and the pca baseline through the registry."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
import yaml
from safetensors.torch import load_file

from trajectory_lib.core.config import RunConfig
from trajectory_lib.dataset import shards as sh
from trajectory_lib.model.config import TrainSection
from trajectory_lib.model.data import ShardBatches
from trajectory_lib.model.torch_fk import TorchFK
from trajectory_lib.model.training import train
from tests.planned import planned_batches

pytestmark = pytest.mark.slow  # real trainings of hundreds of steps: not in the quick tier

ROOT = Path(__file__).resolve().parents[2]
OVERFIT_STEPS = 300


@pytest.fixture(scope="module")
def overfit_set(sample_dir, tmp_path_factory) -> Path:
    """32 real training trajectories (two bundled categories x 20 drawings, 80 % train by key hash)."""
    tmp = tmp_path_factory.mktemp("overfit")
    tasks = ["candle", "duck"]  # 20 drawings each: 32 train, and val and test for each task
    cfg = RunConfig()
    batches = planned_batches(sample_dir, tmp, tasks, 20, cfg)
    manifest = tmp / "shards" / "manifest.json"
    sh.write_shards(batches, tmp / "shards", manifest, tasks=tasks, config=cfg.trajectory_dict(),
                    split_fractions={"train": 0.8, "val": 0.1, "test": 0.1}, shard_size=64)
    with ShardBatches(manifest, "train") as train_split:
        assert train_split.n_samples == 32
    return manifest


def _recipe(name: str) -> TrainSection:
    return TrainSection.from_dict(yaml.safe_load((ROOT / "data_catalog.yaml").read_text())["train"], recipe=name)


def _overfit(name: str, manifest: Path, out: Path):
    """The recipe on the 32 trajectories for OVERFIT_STEPS steps, scored on them (train = val)."""
    s = _recipe(name)
    # without the recipe's denoising criterion: an overfit measures what the code can hold, and
    # input noise is a regulariser (test_a_denoising_trained_model_... covers it)
    loop = replace(s.loop, batch_size=32, max_steps=OVERFIT_STEPS, epochs=10_000, warmup_steps=20,
                   patience=10_000, patience_steps=0, val_split="train", device="cpu", progress=False,
                   input_noise=0.0)
    loss = replace(s.loss, kl_warmup_steps=min(s.loss.kl_warmup_steps, 100))
    # half the default widths: the same verdicts in 0.6x the time (measured 2026-12-23, alone on the
    # 2-core host: fit 3.54 cm in 44 s, paper 25.1 cm; at the default widths fit 3.22 cm in 71 s)
    result = train(replace(s.model, latent=16, channels=(16, 32, 64, 128)), loss, loop, manifest, out, resume=False,
                   recipe=name)
    return result, _mu_tip_max_cm(result.model, manifest)


@torch.no_grad()
def _mu_tip_max_cm(model: torch.nn.Module, manifest: Path, noise_variance: float = 0.0) -> float:
    """Mean over the train split of the max-over-path tip error decoded from z = mu, the encoder
    given the command + N(0, noise_variance) (the evaluation's Gaussian condition)."""
    model = model.cpu().eval()
    fk = TorchFK()
    with ShardBatches(manifest, "train", 64) as data:
        x, label = next(iter(data.epoch(0, 0, shuffle=False)))
    y = model.one_hot(label)
    noise = torch.randn(x.shape, generator=torch.Generator().manual_seed(7)) * noise_variance ** 0.5
    mu, _ = model.encode(x + noise, y)
    return 100 * float(fk.tip_distances(model.decode(mu, y), x).amax(1).mean())


def test_default_recipe_overfits_32_trajectories_and_the_paper_recipe_does_not(overfit_set, tmp_path):
    fit, fit_cm = _overfit("fit", overfit_set, tmp_path / "fit")
    paper, paper_cm = _overfit("paper", overfit_set, tmp_path / "paper")
    assert fit.history[-1].step == paper.history[-1].step == OVERFIT_STEPS
    # measured on 2026-12-18: fit 3.15 cm, paper 24.9 cm (KL 0.09 nats, no active unit)
    assert fit_cm < 4.5, fit_cm  # the fit recipe codes each drawing
    assert paper_cm > 10.0, paper_cm  # the paper's: the class-shaped blur (posterior collapse)
    assert fit.history[-1].val["active_units"] >= 8 and paper.history[-1].val["kl"] < 1.0
    assert fit_cm < 0.5 * paper_cm


def test_a_denoising_trained_model_beats_the_same_model_trained_clean_on_noisy_input(overfit_set, tmp_path):
    """The denoising criterion (loop.input_noise): the encoder sees noisy commands, the decoder
    draws the clean ones. Under the paper's Gaussian noise (variance 0.01) the clean-trained
    encoder is lost; the same model trained with noise is not, and stays close on clean input."""
    s = _recipe("fit")
    loop = replace(s.loop, batch_size=32, max_steps=150, epochs=10_000, warmup_steps=20, patience=10_000,
                   patience_steps=0, val_split="train", device="cpu", progress=False, input_noise=0.0)
    model = replace(s.model, latent=16, channels=(8, 16, 32, 64))
    loss = replace(s.loss, kl_warmup_steps=50)
    clean = train(model, loss, loop, overfit_set, tmp_path / "clean", resume=False, recipe="fit").model
    denoising = train(model, loss, replace(loop, input_noise=1.0, input_noise_min=1e-3), overfit_set,
                      tmp_path / "denoising", resume=False, recipe="fit").model
    scores = {name: (_mu_tip_max_cm(m, overfit_set), _mu_tip_max_cm(m, overfit_set, 0.01))
              for name, m in (("clean", clean), ("denoising", denoising))}
    assert scores["clean"][1] > 2 * scores["clean"][0], scores  # the noise breaks the clean-trained encoder
    assert scores["denoising"][1] < 0.5 * scores["clean"][1], scores
    assert scores["denoising"][0] < 2 * scores["clean"][0], scores


@pytest.mark.parametrize("ema_decay", [0.0, 0.9])
def test_step_budget_ends_mid_epoch_and_resume_is_bit_equal(overfit_set, tmp_path, ema_decay):
    s = _recipe("fit")
    loop = replace(s.loop, batch_size=8, max_steps=10, epochs=100, warmup_steps=2, device="cpu", progress=False,
                   ema_decay=ema_decay)
    model = replace(s.model, latent=16, channels=(8, 16, 32, 64))
    ref = train(model, s.loss, loop, overfit_set, tmp_path / "ref", recipe="fit")
    assert [h.step for h in ref.history] == [4, 8, 10] and ref.epochs_run == 3  # 4 batches an epoch

    class Kill(RuntimeError):
        pass

    def kill(m):
        if m.epoch == 2:
            raise Kill

    with pytest.raises(Kill):
        train(model, s.loss, loop, overfit_set, tmp_path / "cut", callbacks=[kill], recipe="fit")
    resumed = train(model, s.loss, loop, overfit_set, tmp_path / "cut", recipe="fit")
    assert [h.val for h in resumed.history] == [h.val for h in ref.history]
    a, b = load_file(ref.weights), load_file(resumed.weights)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert {"fit_offset", "fit_scale"} <= a.keys()  # the fit space travels with the weights
    if ema_decay:  # the exported weights are the moving average, not the last step's weights
        last = load_file(ref.checkpoint)
        assert not torch.equal(a["mu.weight"], last["model.mu.weight"])
        assert torch.equal(last["best.mu.weight"], a["mu.weight"]) and "ema.mu.weight" in last


def test_pca_baseline_registers_loads_and_reconstructs_its_training_set(overfit_set, tmp_path):
    from trajectory_lib.model import registry
    from trajectory_lib.model.pca import fit_pca, save

    model = fit_pca(overfit_set, 32)  # 32 components for 32 residuals of rank <= 32: exact
    assert _mu_tip_max_cm(model, overfit_set) < 0.05
    small = fit_pca(overfit_set, 4)
    assert 0 < small.meta["explained"] < model.meta["explained"] <= 1.0
    again = fit_pca(overfit_set, 4)  # this process's fit of the same version, as a copy of its own
    assert again is not small and all(torch.equal(a, b) for a, b in zip(again.state_dict().values(),
                                                                           small.state_dict().values()))
    again.W.data.zero_()
    assert float(fit_pca(overfit_set, 4).W.abs().sum()) > 0  # a caller's change does not reach the next one
    assert _mu_tip_max_cm(small, overfit_set) > _mu_tip_max_cm(model, overfit_set)
    weights, sidecar = save(small, tmp_path / "pca")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    run_id = registry.log_baseline(weights, sidecar, uri, artifact_root=tmp_path / "artifacts")
    name = registry.model_name(4, registry.PCA)
    assert name == "pca-latent4" and registry.register(run_id, name, uri) == 1
    loaded, meta = registry.load_model(f"models:/{name}@champion", uri, manifest_path=overfit_set)
    assert meta["format"] == "trajectory_lib.pca/1"
    for k, v in small.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


def test_resampling_gives_the_pen_tip_one_speed_in_the_air_and_on_the_paper(overfit_set):
    """transit_metres_per_rad = 0.30 (the catalog's): a transit's steps follow its tip travel, so
    a step moves the tip about as far in a transit as on a stroke (with 0.05: ~5x farther)."""
    import h5py
    import json

    import numpy as np

    entry = json.loads(overfit_set.read_text())["shards"][0]
    with h5py.File(overfit_set.parent / entry["file"], "r") as f:
        x, pen = f["joints"][:], f["pen"][:].astype(bool)
    fk = TorchFK()
    tip = fk.tip_position(fk.denormalise(torch.as_tensor(x))).numpy()
    step = np.linalg.norm(np.diff(tip, axis=1), axis=2)
    up, down = ~pen[:, 1:] & ~pen[:, :-1], pen[:, 1:] & pen[:, :-1]
    ratio = step[up].mean() / step[down].mean()
    assert 0.6 < ratio < 1.6, ratio


def test_a_pca_residual_cvae_starts_as_the_pca_baseline_of_its_size(overfit_set, tmp_path):
    """residual: pca (cvae.py): before any step, the mu-decode is the baseline's, in every fit
    space, and the linear code travels with the weights."""
    from trajectory_lib.model.checkpoint import config_dict, load_weights, save_weights
    from trajectory_lib.model.cvae import CVAE
    from trajectory_lib.model.data import split_moments
    from trajectory_lib.model.pca import fit_pca_on

    with ShardBatches(overfit_set, "train", 64) as data:
        baseline = fit_pca_on(data, 16)
        moments = split_moments(data)
        x, label = next(iter(data.epoch(0, 0, shuffle=False)))
    base = _recipe("fit").model
    for normalization in ("dataset", "limits"):
        model = CVAE(replace(base, latent=16, n_tasks=2, residual="pca", normalization=normalization)).double()
        model.fit_statistics(*moments, linear=(baseline.W.detach(), baseline.E.detach()))
        xd, y = x.double(), model.one_hot(label)
        mu, _ = model.encode(xd, y)
        mu_pca, _ = baseline.double().encode(xd, y)
        assert torch.allclose(mu, mu_pca, atol=1e-5), (mu - mu_pca).abs().max()  # float32 baseline
        assert torch.allclose(model.decode(mu, y), baseline.decode(mu_pca, y), atol=1e-6)
        weights, _ = save_weights(tmp_path / normalization, model.float().state_dict(),
                                  {"model_config": config_dict(model.cfg)})
        loaded, _ = load_weights(weights)
        assert torch.allclose(loaded.decode(loaded.encode(x, y.float())[0], y.float()),
                              model.decode(model.encode(x, y.float())[0], y.float()))
    # and the baseline is not the identity: it leaves an error for the network to learn
    assert _mu_tip_max_cm(baseline.float(), overfit_set) > 0.5


def test_an_identical_pca_fit_waits_for_the_one_under_way_and_reuses_its_version(overfit_set, tmp_path):
    """Two fits of one pca family at once register one version (model/lifecycle.py): the second
    waits on the folder's lock (on_wait), then finds the version the first registered. The lock
    is held here, as a fit under way elsewhere holds it."""
    import threading

    from trajectory_lib.core.fileio import exclusive_lock
    from trajectory_lib.model import lifecycle

    uri, out = f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "pca4"
    kwargs = dict(uri=uri, data_format="simplified", artifact_root=tmp_path / "artifacts")
    first = lifecycle.fit_and_register_baseline(overfit_set, 4, out, **kwargs)
    assert not first["reused"] and first["version"] == 1
    waited, results = threading.Event(), []
    with exclusive_lock(out / lifecycle.REGISTER_LOCK):
        second = threading.Thread(target=lambda: results.append(
            lifecycle.fit_and_register_baseline(overfit_set, 4, out, on_wait=waited.set, **kwargs)))
        second.start()
        assert waited.wait(60), "the second fit never waited for the lock"
        assert second.is_alive() and not results  # it waits while the lock is held
    second.join(60)
    assert results and results[0]["reused"] and (results[0]["version"], results[0]["run_id"]) == (1, first["run_id"])
