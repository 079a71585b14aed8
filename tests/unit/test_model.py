"""CVAE model library: config checks, shapes, torch FK against Pinocchio, losses, safetensors."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from trajectory_lib.core.config import ConfigError
from trajectory_lib.model.checkpoint import load_checkpoint, load_weights, save_checkpoint, save_weights
from trajectory_lib.model.config import LATENT_SIZES, LossConfig, ModelConfig, TrainSection, model_from_dict, train_from_dict
from trajectory_lib.model.cvae import CVAE
from trajectory_lib.model.losses import cvae_loss, kl_divergence
from trajectory_lib.model.torch_fk import TorchFK
from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import PAPER_LOWER, PAPER_UPPER, PandaModel

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def robot() -> PandaModel:
    return PandaModel()


# ----------------------------------------------------------------------------- config


def test_config_defaults_and_one_line_errors():
    assert TrainSection.from_dict({}) == TrainSection()
    cases = [({"model": {"latent": 17}}, "train.model.latent = 17"),
             ({"model": {"colour": 1}}, "unknown keys in train.model: ['colour']"),
             ({"loss": {"kind": "mse"}}, "train.loss.kind = 'mse'"),
             ({"loop": {"learning_rate": 0}}, "train.loop.learning_rate = 0: must be a number > 0"),
             ({"loop": {"patience": 2.5}}, "train.loop.patience = 2.5: must be an integer >= 1"),
             ({"loop": {"device": "tpu"}}, "train.loop.device = 'tpu'"),
             ({"model": {"channels": [8, 8, 8, 8, 8, 8, 8, 8, 8, 8]}}, "train.model.n_steps = 512"),
             ({"optimiser": {}}, "unknown train configuration sections")]
    for data, message in cases:
        with pytest.raises(ConfigError, match="^" + message.replace("[", r"\[").replace("]", r"\]")) as exc:
            TrainSection.from_dict(data)
        assert "\n" not in str(exc.value)


def test_catalog_train_section_parses():
    import yaml

    catalog = yaml.safe_load((ROOT / "data_catalog.yaml").read_text())
    assert "train" in catalog, "data_catalog.yaml has no train section"
    section = TrainSection.from_dict(catalog["train"])
    assert section.model.latent in LATENT_SIZES and section.loss.kind == "paper"


# ----------------------------------------------------------------------------- model


@pytest.mark.parametrize("latent", LATENT_SIZES)
def test_shapes_for_every_latent_size(latent):
    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=latent, n_tasks=8))
    x = torch.rand(3, 512, 7)
    label = torch.tensor([0, 3, 7])
    x_hat, mu, logvar = model(x, label)
    assert x_hat.shape == (3, 512, 7) and mu.shape == logvar.shape == (3, latent)
    assert float(x_hat.detach().min()) > 0 and float(x_hat.detach().max()) < 1  # sigmoid
    prior = model.decode(torch.randn(5, latent), model.one_hot(torch.arange(5)))
    assert prior.shape == (5, 512, 7)


def test_shapes_follow_the_config_not_constants():
    model = CVAE(ModelConfig(latent=16, channels=(4, 8, 16), kernel=4, stride=2, hidden=32, n_joints=3,
                             n_steps=64, n_tasks=2))
    x_hat, mu, _ = model(torch.rand(2, 64, 3), torch.tensor([0, 1]))
    assert x_hat.shape == (2, 64, 3) and mu.shape == (2, 16)
    with pytest.raises(ValueError, match="n_tasks is None"):
        CVAE(ModelConfig())
    with pytest.raises(ConfigError, match="n_steps = 100"):
        model_from_dict({"n_steps": 100})


def test_label_changes_the_output():
    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=16, n_tasks=4))
    z = torch.randn(1, 16)
    a, b = model.decode(z, model.one_hot(torch.tensor([0]))), model.decode(z, model.one_hot(torch.tensor([1])))
    assert not torch.equal(a, b)


# ----------------------------------------------------------------------------- torch FK


def test_torch_fk_equals_pinocchio_float64(robot):
    fk = TorchFK(robot).double()
    q = np.random.default_rng(1).uniform(PAPER_LOWER, PAPER_UPPER, (200, 7))
    tip, R = fk.tip_pose(torch.tensor(q).reshape(4, 50, 7))
    tip, R = tip.reshape(-1, 3).numpy(), R.reshape(-1, 3, 3).numpy()
    scratch = robot.scratch()
    for i in range(len(q)):
        p_ref, R_ref = scratch.tip_pose(q[i])
        assert np.linalg.norm(tip[i] - p_ref) < 1e-6
        assert np.abs(R[i] - R_ref).max() < 1e-9
    np.testing.assert_allclose(fk.tip_position(torch.tensor(q)).numpy(), BatchKinematics(robot).tip(q)[0], atol=1e-9)


def test_torch_fk_gradient_is_the_pinocchio_jacobian(robot):
    """Two routes to d tip / d q: autograd through TorchFK, Pinocchio's frame Jacobian."""
    fk = TorchFK(robot).double()
    scratch = robot.scratch()
    for q in np.random.default_rng(2).uniform(PAPER_LOWER, PAPER_UPPER, (5, 7)):
        J = torch.autograd.functional.jacobian(fk.tip_position, torch.tensor(q))
        np.testing.assert_allclose(J.numpy(), scratch.tip_jacobian(q)[:3], atol=1e-9)


def test_tip_distance_metres_and_finite_gradient(robot):
    fk = TorchFK(robot).double()
    x = torch.rand(2, 16, 7, dtype=torch.float64)
    x_hat = x.clone().requires_grad_(True)
    d = fk.tip_distance(x_hat, x)
    d.backward()
    assert float(d.detach()) < 1e-8 and torch.isfinite(x_hat.grad).all()  # equal tips: no NaN gradient
    q, q2 = fk.denormalise(x), fk.denormalise(torch.rand(2, 16, 7, dtype=torch.float64))
    ref = np.linalg.norm(BatchKinematics(robot).tip(q.reshape(-1, 7).numpy())[0]
                         - BatchKinematics(robot).tip(q2.reshape(-1, 7).numpy())[0], axis=1).mean()
    assert float(fk.tip_distance((q2 - fk.lower[:, 0]) / fk.span[:, 0], x)) == pytest.approx(ref, rel=1e-9)


# ----------------------------------------------------------------------------- losses


def test_loss_reductions_as_documented(robot):
    torch.manual_seed(0)
    x, x_hat = torch.rand(4, 512, 7), torch.rand(4, 512, 7)
    mu, logvar = torch.randn(4, 16), torch.randn(4, 16)
    parts = cvae_loss(LossConfig(kl_weight=0.5), x_hat, x, mu, logvar)
    assert float(parts["recon"]) == pytest.approx(float((x_hat - x).abs().sum() / 4), rel=1e-5)
    assert float(parts["mae"]) == pytest.approx(float((x_hat - x).abs().mean()), rel=1e-5)
    normal = torch.distributions.Normal
    ref_kl = torch.distributions.kl_divergence(normal(mu, (0.5 * logvar).exp()), normal(0.0, 1.0)).sum(1).mean()
    assert float(parts["kl"]) == pytest.approx(float(ref_kl), rel=1e-5)
    assert float(parts["total"]) == pytest.approx(float(parts["recon"] + 0.5 * parts["kl"]), rel=1e-6)
    assert torch.isnan(parts["task_space"])
    assert float(kl_divergence(torch.zeros(3, 8), torch.zeros(3, 8))) == 0.0
    fk = TorchFK(robot)
    ts = cvae_loss(LossConfig(kind="task-space", task_space_weight=100.0), x_hat, x, mu, logvar, fk)
    assert 0 < float(ts["task_space"]) < 2  # metres
    assert float(ts["total"]) == pytest.approx(float(ts["recon"] + ts["kl"] + 100 * ts["task_space"]), rel=1e-5)


def test_pen_head_writes_one_logit_per_step_and_its_loss_is_the_summed_bce_of_the_pen_down_steps(robot):
    torch.manual_seed(0)
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, pen_head=True)
    model = CVAE(cfg)
    x, label = torch.rand(3, 32, 7), torch.tensor([0, 1, 1])
    y = model.one_hot(label)
    z = torch.randn(3, 16)
    x_hat, logit = model.decode_with_pen(z, y)
    assert logit.shape == (3, 32) and torch.equal(model.decode(z, y), x_hat)
    assert 0 <= float(x_hat.detach().min()) and float(x_hat.detach().max()) <= 1  # the sigmoid is on the joints only
    torch.manual_seed(0)
    plain = CVAE(replace(cfg, pen_head=False))
    assert plain.decode_with_pen(z, y)[1] is None
    assert torch.equal(plain.decode(z, y), x_hat)  # built last: every other weight starts the same
    fk = TorchFK(robot)
    height = fk.tip_position(fk.denormalise(x))[..., 2]
    down = (height <= height.amin(dim=1, keepdim=True) + 0.005).float()
    mu, logvar = torch.zeros(3, 16), torch.zeros(3, 16)
    x_hat, logit = x_hat.detach(), logit.detach()  # values only: no graph to convert to scalars
    on = cvae_loss(LossConfig(pen_state_weight=2.0), x_hat, x, mu, logvar, fk, pen_logit=logit)
    off = cvae_loss(LossConfig(), x_hat, x, mu, logvar, fk)
    bce = -(down * torch.log(torch.sigmoid(logit)) + (1 - down) * torch.log(1 - torch.sigmoid(logit))).sum(1).mean()
    assert float(on["pen_state"]) == pytest.approx(float(bce), rel=1e-5)
    assert float(on["total"]) == pytest.approx(float(off["total"] + 2.0 * bce), rel=1e-5)
    assert torch.isnan(off["pen_state"])


def test_the_pen_head_leaves_the_joints_training_bit_equal(robot):
    """The head reads detached features: with the same seed, a few steps of training give the
    same joint weights with and without it (the head's own weights do learn)."""
    fk = TorchFK(robot)
    x, label = torch.rand(4, 32, 7), torch.tensor([0, 1, 1, 0])
    trained = {}
    for head in (False, True):
        torch.manual_seed(0)
        model = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, pen_head=head))
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        start = {k: v.clone() for k, v in model.state_dict().items()}
        for _ in range(3):
            x_hat, pen, mu, logvar = model.forward_with_pen(x, label, torch.Generator().manual_seed(1))
            opt.zero_grad()
            cvae_loss(LossConfig(pen_state_weight=5.0, tip_weight=1000.0), x_hat, x, mu, logvar, fk,
                      pen_logit=pen)["total"].backward()
            opt.step()
        trained[head] = model.state_dict()
        if head:
            assert any(not torch.equal(v, start[k]) for k, v in trained[head].items() if k.startswith("pen_decoder"))
    assert trained[False].keys() == {k for k in trained[True] if not k.startswith("pen_decoder")}
    for k, v in trained[False].items():
        assert torch.equal(v, trained[True][k]), k


def test_kl_against_a_learned_conditional_prior_matches_torch_and_the_prior_samples_it():
    torch.manual_seed(0)
    mu, logvar = torch.randn(5, 16), torch.randn(5, 16)
    m, log_v = torch.randn(5, 16), torch.randn(5, 16)
    parts = cvae_loss(LossConfig(), torch.zeros(5, 512, 7), torch.zeros(5, 512, 7), mu, logvar, prior=(m, log_v))
    normal = torch.distributions.Normal
    ref = torch.distributions.kl_divergence(normal(mu, (0.5 * logvar).exp()), normal(m, (0.5 * log_v).exp()))
    assert float(parts["kl"]) == pytest.approx(float(ref.sum(1).mean()), rel=1e-5)
    # a learned prior starts as N(0, I): the same KL and the same prior draws as the standard one
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=3)
    learned, standard = CVAE(replace(cfg, prior="learned")), CVAE(cfg)
    y = learned.one_hot(torch.tensor([0, 1, 2, 2]))
    assert standard.prior(y) is None and torch.equal(learned.prior(y)[0], torch.zeros(4, 16))
    draw = lambda model: model.sample_prior(y, torch.Generator().manual_seed(3))  # noqa: E731
    assert torch.equal(draw(learned), draw(standard))
    with torch.no_grad():
        learned.prior_mu[2] = 5.0
        learned.prior_logvar[2] = math.log(0.01)
    big = learned.one_hot(torch.full((4000,), 2))
    z = learned.sample_prior(big, torch.Generator().manual_seed(0)).detach()
    assert abs(float(z.mean()) - 5.0) < 0.01 and abs(float(z.std()) - 0.1) < 0.01


# ----------------------------------------------------------------------------- safetensors


def _safetensors_header(path: Path) -> dict:
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    return json.loads(raw[8:8 + n])


def test_encoder_tip_channels_are_the_standardised_fk_of_the_input_and_reach_mu(tmp_path, robot):
    torch.manual_seed(0)
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, normalization="dataset", encoder_tip=True)
    model = CVAE(cfg)
    task_mean = 0.45 + 0.1 * np.random.default_rng(0).random((2, 32, 7))
    model.fit_statistics(np.full(7, 0.5), np.full(7, 0.05), task_mean)
    x = torch.as_tensor(task_mean, dtype=torch.float32)
    tips = model._tip_channels(x).reshape(-1, 3).double()
    # standardised by the task means' own tip statistics: mean 0, std 1 over those paths
    assert torch.allclose(tips.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-4)
    assert torch.allclose(tips.std(0), torch.ones(3, dtype=torch.float64), atol=1e-4)
    # and they are FK in metres: undo the standardisation, compare with Pinocchio-checked numpy FK
    world = tips * model.tip_scale.double() + model.tip_offset.double()
    q = PAPER_LOWER + task_mean.reshape(-1, 7) * (PAPER_UPPER - PAPER_LOWER)
    assert np.allclose(world.numpy(), BatchKinematics(robot).tip(q)[0], atol=1e-5)
    # with the joint channels' weights zeroed, mu still follows the input: through the tip channels
    with torch.no_grad():
        model.encoder[0].weight[:, :7].zero_()
    y = model.one_hot(torch.tensor([0, 0]))
    mu = model.encode(torch.stack([x[0], x[1]]), y)[0]
    assert not torch.allclose(mu[0], mu[1])
    weights, _ = save_weights(tmp_path, model.state_dict(), {"model_config": json.loads(json.dumps(cfg.__dict__))})
    loaded, _ = load_weights(weights)
    assert torch.equal(loaded.tip_offset, model.tip_offset) and torch.equal(loaded.tip_scale, model.tip_scale)


def test_encoder_dropout_acts_in_training_only():
    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, encoder_dropout=0.5))
    x, y = torch.rand(3, 32, 7), model.one_hot(torch.tensor([0, 1, 1]))
    model.train()
    assert not torch.equal(model.encode(x, y)[0], model.encode(x, y)[0])
    model.eval()
    assert torch.equal(model.encode(x, y)[0], model.encode(x, y)[0])
    # a rate of 1 drops everything: rejected in one line
    with pytest.raises(ConfigError, match="encoder_dropout"):
        model_from_dict({"encoder_dropout": 1.0})


def test_encoder_channels_widen_the_encoder_only(tmp_path):
    """encoder_channels (config.py): the encoder gets its own widths, the decoder keeps channels';
    the weights load back into the same shapes; a list of the wrong length is refused in one line."""
    base = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2)
    wide = replace(base, encoder_channels=(8, 16))
    narrow_model, wide_model = CVAE(base), CVAE(wide)

    def count(module: torch.nn.Module) -> int:
        return sum(p.numel() for p in module.parameters())

    assert count(wide_model.decoder) == count(narrow_model.decoder)
    assert count(wide_model) > count(narrow_model)
    x, label = torch.rand(3, 32, 7), torch.tensor([0, 1, 1])
    x_hat, mu, _ = wide_model(x, label)
    assert x_hat.shape == (3, 32, 7) and mu.shape == (3, 16)
    weights, _ = save_weights(tmp_path, wide_model.state_dict(),
                              {"model_config": json.loads(json.dumps(wide.__dict__))})
    loaded, _ = load_weights(weights)
    assert torch.equal(loaded.encode(x, wide_model.one_hot(label))[0], wide_model.eval().encode(x, wide_model.one_hot(label))[0])
    with pytest.raises(ConfigError, match=r"^train.model.encoder_channels = \[8\]: must be empty or 2 integers") as exc:
        model_from_dict({"channels": [4, 8], "n_steps": 32, "encoder_channels": [8]})
    assert "\n" not in str(exc.value)


def test_encoder_smoothing_keeps_lines_and_divides_white_noise_by_the_kernels_energy():
    """encoder_smoothing (cvae.py): a normalised symmetric kernel keeps a constant (ends included,
    repeated) and a line (inside), and white noise's variance falls by sum(w^2) = 1 / (2 sqrt(pi)
    sigma) for a wide Gaussian; sigma 0 is the model without it, weight for weight."""
    from trajectory_lib.model.cvae import gaussian_kernel

    w = gaussian_kernel(4.0)
    assert len(w) == 25 and abs(float(w.sum()) - 1) < 1e-6 and torch.equal(w, w.flip(0))
    model = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=256, n_tasks=2, encoder_smoothing=4.0))
    t = torch.arange(256, dtype=torch.float64)
    line = torch.stack([0.3 + 0.01 * t] * 7, dim=1)[None]
    inner = slice(12, -12)
    assert torch.allclose(model._smoothed(line.float())[0, inner], line[0, inner].float(), atol=1e-5)
    const = torch.full((1, 256, 7), 0.7)
    assert torch.allclose(model._smoothed(const), const, atol=1e-6)
    noise = torch.randn(64, 256, 7, generator=torch.Generator().manual_seed(0))
    ratio = float(model._smoothed(noise)[:, inner].var() / noise.var())
    assert abs(ratio - float((w ** 2).sum())) < 0.01 and abs(ratio - 1 / (2 * np.pi ** 0.5 * 4.0)) < 0.01
    torch.manual_seed(0)
    plain = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2))
    torch.manual_seed(0)
    off = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, encoder_smoothing=0.0))
    x, y = torch.rand(3, 32, 7), plain.one_hot(torch.tensor([0, 1, 1]))
    assert torch.equal(plain.encode(x, y)[0], off.encode(x, y)[0])
    assert "smoothing_kernel" not in model.state_dict()  # fixed by the config: the weights load without it
    with pytest.raises(ConfigError, match="encoder_smoothing"):
        model_from_dict({"encoder_smoothing": -1.0})


def test_encoder_noise_level_reads_white_noise_and_not_a_piecewise_linear_path():
    """encoder_noise_level (cvae.py): the MAD of second differences is 0 on a piecewise-linear
    path (what the resampling writes), sigma on white Gaussian noise over it, and the
    channels are constant over time and order clean below noisy."""
    t = torch.arange(512, dtype=torch.float64) / 512
    path = torch.stack([torch.where(t < 0.4, 0.2 + t, 0.6 - 0.3 * (t - 0.4))] * 7, dim=1)[None]
    assert float(CVAE.noise_level(path).abs().max()) < 1e-12
    gen = torch.Generator().manual_seed(0)
    for sigma in (0.01, 0.1):
        noisy = path + sigma * torch.randn(16, 512, 7, generator=gen, dtype=torch.float64)
        est = CVAE.noise_level(noisy)
        # unbiased; one estimate from 510 correlated differences spreads ~7 %
        assert est.shape == (16, 7) and abs(float(est.mean()) / sigma - 1) < 0.03
        assert float((est / sigma - 1).abs().max()) < 0.3
    model = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=512, n_tasks=2, encoder_noise_level=True))
    clean, noisy = model.noise_channels(path.float()), model.noise_channels((path + 0.1 * torch.randn(
        1, 512, 7, generator=gen, dtype=torch.float64)).float())
    assert torch.equal(clean, clean[:, :1].expand_as(clean)) and float(clean.max()) < -1 < 1 < float(noisy.min())
    assert model.encode(path.float(), model.one_hot(torch.tensor([1])))[0].shape == (1, 16)
    with pytest.raises(ConfigError, match="encoder_noise_level"):
        model_from_dict({"encoder_noise_level": 1})


def test_the_noise_conditional_decoder_reads_the_commands_noise_and_draws_clean_by_default():
    """decoder_noise_level (cvae.py): forward decodes with the input's noise level, a clean command's
    level reads as no level at all (what a prior's new drawing gets), a noisy one's changes the
    drawing, and the evaluation's sampler passes it (the default model has none to pass)."""
    from trajectory_lib.evaluation.sampling import Sampler

    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=64, n_tasks=2, decoder_noise_level=True)
    torch.manual_seed(0)
    model = CVAE(cfg).eval()
    t = torch.arange(64, dtype=torch.float32) / 64
    clean = torch.stack([torch.where(t < 0.5, 0.3 + 0.2 * t, 0.5 - 0.1 * t)] * 7, dim=1)[None].expand(2, -1, -1)
    noisy = clean + 0.1 * torch.randn(2, 64, 7, generator=torch.Generator().manual_seed(0))
    label = torch.tensor([0, 1])
    y = model.one_hot(label)
    z = torch.randn(2, 16, generator=torch.Generator().manual_seed(1))
    assert float(model.input_noise(clean).max()) < 1e-7  # float32 rounding of a piecewise-linear path
    assert torch.allclose(model.decode(z, y), model.decode(z, y, model.input_noise(clean)), atol=1e-5)
    assert not torch.allclose(model.decode(z, y), model.decode(z, y, model.input_noise(noisy)), atol=1e-4)
    x_hat, mu, logvar = model(noisy, label, generator=torch.Generator().manual_seed(2))
    z_drawn = model.reparameterize(mu, logvar, torch.Generator().manual_seed(2))
    assert torch.allclose(x_hat, model.decode(z_drawn, y, model.input_noise(noisy)))
    sampler = Sampler(model, np.eye(3))
    mu_noisy = model.encode(noisy, y)[0]
    assert np.allclose(sampler.from_mean(noisy.numpy(), label.numpy()),
                       model.decode(mu_noisy, y, model.input_noise(noisy)).detach().numpy(), atol=1e-6)
    assert CVAE(replace(cfg, decoder_noise_level=False)).input_noise(noisy) is None
    with pytest.raises(ConfigError, match="decoder_noise_level"):
        model_from_dict({"decoder_noise_level": "yes"})


def test_bfloat16_training_keeps_the_code_and_the_joints_in_float32():
    """loop.precision bfloat16 (training.py): under the loop's autocast the convolutions run in
    bfloat16 but the code heads and the output layer in float32 (cvae.py _full_precision), so the joints
    are not rounded to bfloat16's 3 digits; outside an autocast nothing changes; bad values are one
    config line."""
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=64, n_tasks=2)
    torch.manual_seed(0)
    model = CVAE(cfg)
    x = 0.5 + 0.03 * torch.randn(3, 64, 7, generator=torch.Generator().manual_seed(0))
    label = torch.tensor([0, 1, 0])
    seen: dict[str, torch.dtype] = {}
    hooks = [m.register_forward_hook(lambda mod, inp, out, name=name: seen.__setitem__(name, out.dtype))
             for name, m in (("first conv", model.encoder[0]), ("mu", model.mu), ("output", model.decoder[-1]))]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        x_hat, mu, logvar = model(x, label, generator=torch.Generator().manual_seed(1))
    assert seen == {"first conv": torch.bfloat16, "mu": torch.float32, "output": torch.float32}
    assert x_hat.dtype == mu.dtype == logvar.dtype == torch.float32
    with torch.no_grad():
        reference, *_ = model(x, label, generator=torch.Generator().manual_seed(1))
    assert float((x_hat - reference).abs().max()) < 0.01  # bfloat16 features, the same network
    assert float((x_hat - reference).abs().max()) > 0  # and it did run in bfloat16
    for h in hooks:
        h.remove()
    model(x, label)
    assert set(seen.values()) == {torch.float32}
    # the residuals' linear terms (task mean, pca code) are most of x_hat and mu: float32 as well
    pca = CVAE(replace(cfg, residual="pca"))
    d = 64 * 7
    pca.fit_statistics(np.full(7, 0.5), np.full(7, 0.03), np.full((2, 64, 7), 0.5),
                       linear=(0.01 * torch.randn(d, 16, dtype=torch.float64), 0.01 * torch.randn(d, 16, dtype=torch.float64)))
    y = pca.one_hot(label)
    with torch.no_grad():
        mu32 = pca.encode(x, y)[0]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert pca._task_mean(y).dtype == torch.float32
            mu16 = pca.encode(x, y)[0]
            assert pca.decode(mu16, y).dtype == torch.float32
    assert torch.equal(mu16, mu32)  # the mu head starts at 0 under residual pca: mu is the linear code
    with pytest.raises(ConfigError, match="precision"):
        train_from_dict({"precision": "float16"})
    from trajectory_lib.model.training import resolve_precision

    native = torch.cpu._is_avx512_bf16_supported()
    assert resolve_precision("auto", torch.device("cpu")) == ("bfloat16" if native else "float32")
    assert [resolve_precision(p, torch.device("cpu")) for p in ("float32", "bfloat16")] == ["float32", "bfloat16"]
    with pytest.raises(ConfigError, match="fused_optimizer"):
        train_from_dict({"fused_optimizer": "yes"})
    with pytest.raises(ConfigError, match="only with optimizer adamw"):
        train_from_dict({"fused_optimizer": True})  # the loop's default optimiser is the paper's RMSprop


def test_the_denoising_encoder_reads_the_noisy_commands_and_only_them():
    """denoising_encoder_above (cvae.py): clean rows get the codes of the same model without the
    second encoder (built last, so the shared weights are the same seeded draws), noisy rows the
    second encoder's, and each encoder's weights get gradients from its own rows only."""
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=64, n_tasks=2)
    torch.manual_seed(0)
    one = CVAE(cfg)
    torch.manual_seed(0)
    two = CVAE(replace(cfg, denoising_encoder_above=1e-3))
    t = torch.arange(64, dtype=torch.float32) / 64
    clean = torch.stack([0.3 + 0.2 * t] * 7, dim=1)[None].expand(3, -1, -1)
    noisy = clean + 0.1 * torch.randn(3, 64, 7, generator=torch.Generator().manual_seed(0))
    x, y = torch.cat([clean, noisy]), one.one_hot(torch.tensor([0, 1, 0, 1, 0, 1]))
    mu, logvar = two.encode(x, y)
    assert torch.equal(mu[:3], one.encode(clean, y[:3])[0]) and torch.equal(logvar[:3], one.encode(clean, y[:3])[1])
    assert torch.allclose(mu[3:], CVAE._encode_with(tuple(two.denoising.values()), torch.cat(
        [two.to_fit(noisy), y[3:, None, :].expand(-1, 64, -1)], dim=2))[0])
    assert not torch.allclose(mu[3:], one.encode(noisy, y[3:])[0])
    two.encode(clean, y[:3])[0].sum().backward()
    assert float(two.mu.weight.grad.abs().sum()) > 0 and two.denoising["mu"].weight.grad is None
    two.zero_grad(set_to_none=True)
    two.encode(noisy, y[3:])[0].sum().backward()
    assert two.mu.weight.grad is None and float(two.denoising["mu"].weight.grad.abs().sum()) > 0


def test_noisy_rows_train_only_the_encoder_under_input_noise_encoder_only():
    """loop.input_noise_encoder_only (training.py): the noisy rows are decoded by detached weights,
    so the decoder's gradients come from the clean rows alone, while the encoder gets both; the
    corruption is the default's draw for draw, and input_noise_gaussian sets the noise kinds."""
    from trajectory_lib.model.config import TrainConfig
    from trajectory_lib.model.training import _forward_noisy_encoder_only, corrupt, corrupt_with_mask

    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, normalization="dataset"))
    cfg = TrainConfig(input_noise=0.5, input_noise_encoder_only=True)
    x, label = torch.rand(16, 32, 7), torch.tensor([0, 1] * 8)
    x_in, noisy = corrupt_with_mask(x, cfg, torch.Generator().manual_seed(3))
    assert torch.equal(x_in, corrupt(x, cfg, torch.Generator().manual_seed(3))) and 0 < int(noisy.sum()) < 16
    assert torch.equal(x_in[~noisy], x[~noisy]) and not torch.equal(x_in[noisy], x[noisy])
    x2, label2, x_hat, _, mu, _ = _forward_noisy_encoder_only(model, x, label, cfg, torch.Generator().manual_seed(3))
    n_clean = int((~noisy).sum())
    assert torch.equal(x2[:n_clean], x[~noisy]) and torch.equal(label2[n_clean:], label[noisy])
    decoder = [p for n, p in model.named_parameters() if n.startswith("decoder")]
    x_hat[n_clean:].sum().backward(retain_graph=True)
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for p in decoder)
    assert float(model.mu.weight.grad.abs().sum()) > 0
    x_hat[:n_clean].sum().backward()
    assert all(float(p.grad.abs().sum()) > 0 for p in decoder if p.dim() > 1)
    for share in (0.0, 1.0):  # uniform noise never exceeds its peak (<= 0.01); every Gaussian row does
        x_in, noisy = corrupt_with_mask(torch.zeros(64, 32, 7), TrainConfig(input_noise=1.0, input_noise_gaussian=share),
                                        torch.Generator().manual_seed(0))
        peaks = x_in.abs().amax(dim=(1, 2))
        assert bool(noisy.all()) and (bool((peaks <= 0.01).all()) if share == 0 else bool((peaks > 0.01).all()))


def test_encoder_clip_leaves_commands_within_it_as_they_are():
    """encoder_clip (cvae.py): a command within c of the fit offset encodes as without the clip;
    one pushed past it encodes as the command clipped to c."""
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2)
    torch.manual_seed(0)
    plain = CVAE(cfg)
    torch.manual_seed(0)
    clipped = CVAE(replace(cfg, encoder_clip=0.5))
    y = plain.one_hot(torch.tensor([0, 1]))
    inside = 0.3 * torch.rand(2, 32, 7)
    assert torch.equal(clipped.encode(inside, y)[0], plain.encode(inside, y)[0])
    outside = inside + 2.0
    assert torch.equal(clipped.encode(outside, y)[0], plain.encode(outside.clamp(-0.5, 0.5), y)[0])
    assert not torch.equal(clipped.encode(outside, y)[0], plain.encode(outside, y)[0])


def test_encoder_subspace_is_an_orthogonal_projection_around_the_task_mean():
    """encoder_subspace (cvae.py): m_y + (x - m_y) U U^T keeps a command in the subspace (around
    its task's mean) as it is, is idempotent, and keeps m / D of white noise's energy."""
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2, encoder_subspace=8)
    model = CVAE(cfg)
    d = 32 * 7
    gen = torch.Generator().manual_seed(0)
    U = torch.linalg.qr(torch.randn(d, 8, generator=gen, dtype=torch.float64))[0]
    means = torch.rand(2, d, generator=gen, dtype=torch.float64)
    model.double().fit_subspace(means.numpy(), U.numpy())
    y = model.one_hot(torch.tensor([1, 0])).double()
    inside = (means[[1, 0]] + torch.randn(2, 8, generator=gen, dtype=torch.float64) @ U.t()).view(2, 32, 7)
    assert torch.allclose(model.projected(inside, y), inside, atol=1e-12)
    noise = torch.randn(2000, 32, 7, generator=gen, dtype=torch.float64)
    labels = model.one_hot(torch.zeros(2000, dtype=torch.long)).double()
    kept = model.projected(means[0].view(32, 7) + noise, labels) - means[0].view(32, 7)
    assert torch.allclose(model.projected(means[0].view(32, 7) + kept, labels) - means[0].view(32, 7), kept, atol=1e-10)
    assert abs(float(kept.square().sum() / noise.square().sum()) - 8 / d) < 0.005
    assert model.encode(inside, y)[0].shape == (2, 16)
    assert {"subspace_mean", "subspace_U"} <= model.state_dict().keys()  # they travel with the weights
    with pytest.raises(ConfigError, match="encoder_subspace"):  # one line, not a traceback from the fit
        model_from_dict({"encoder_subspace": 512 * 7})


def test_weights_and_checkpoint_round_trip_without_pickle(tmp_path):
    torch.manual_seed(0)
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=32, n_tasks=2)
    model = CVAE(cfg)
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-3)
    x, label = torch.rand(3, 32, 7), torch.tensor([0, 1, 1])
    for _ in range(2):
        opt.zero_grad()
        model(x, label)[0].sum().backward()
        opt.step()
    weights, sidecar = save_weights(tmp_path, model.state_dict(), {"model_config": json.loads(json.dumps(
        cfg.__dict__)), "tasks": ["a", "b"], "epoch": 2})
    header = _safetensors_header(weights)  # plain JSON header + raw tensor bytes: nothing to unpickle
    assert {v["dtype"] for k, v in header.items() if k != "__metadata__"} == {"F32"}
    loaded, meta = load_weights(weights)
    assert meta["tasks"] == ["a", "b"] and meta["epoch"] == 2
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])

    ckpt = save_checkpoint(tmp_path / "checkpoint.safetensors", model, opt, {"epoch": 2, "best": float("inf")})
    assert not list(tmp_path.glob("*.tmp"))
    expected = torch.rand(4)  # the RNG stream after the save
    model2 = CVAE(replace(cfg))
    opt2 = torch.optim.RMSprop(model2.parameters(), lr=1e-3)
    state, best = load_checkpoint(ckpt, model2, opt2)
    assert state == {"epoch": 2, "best": float("inf")} and best is None
    assert torch.equal(torch.rand(4), expected)  # RNG restored to the saved state
    saved, restored = opt.state_dict()["state"], opt2.state_dict()["state"]
    assert saved.keys() == restored.keys()
    for pid, a in saved.items():
        assert a.keys() == restored[pid].keys() and all(torch.equal(a[n], restored[pid][n]) for n in a)
    for k, v in model.state_dict().items():
        assert torch.equal(v, model2.state_dict()[k])


def test_ema_update_is_the_warmed_up_exponential_average_of_the_weights():
    from trajectory_lib.model.training import ema_update

    torch.manual_seed(0)
    cfg = ModelConfig(latent=4, channels=(4, 8), n_steps=32, n_tasks=2)
    model, averaged = CVAE(cfg), CVAE(cfg)
    averaged.load_state_dict(model.state_dict())
    expected = [p.detach().clone() for p in model.parameters()]
    for step in range(30):
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
        ema_update(averaged, model, 0.9, step)
        d = min(0.9, (1 + step) / (10 + step))  # 0.1 at step 0: the average starts near the weights
        expected = [d * e + (1 - d) * p.detach() for e, p in zip(expected, model.parameters())]
    for e, a, p in zip(expected, averaged.parameters(), model.parameters()):
        assert torch.allclose(a, e, atol=1e-5) and not torch.allclose(a, p)


def _refinement_case():
    """An untrained CVAE of the fit recipe's kind and four smooth trajectories of two tasks."""
    torch.manual_seed(0)
    cfg = ModelConfig(latent=8, channels=(8, 16, 32, 64), n_tasks=2, normalization="dataset", output="linear",
                      prior="learned")
    model = CVAE(cfg).eval()
    model.fit_statistics(np.full(7, 0.5), np.full(7, 0.05), np.full((2, 512, 7), 0.5))
    t = torch.linspace(0, 1, 512)[None, :, None]
    x = (0.5 + 0.05 * torch.sin(6 * t * torch.arange(1, 8) + torch.arange(4)[:, None, None])).float()
    return model, x, model.one_hot(torch.tensor([0, 1, 0, 1]))


def test_refined_posterior_lowers_each_datums_own_loss_and_leaves_the_weights():
    from trajectory_lib.model.inference import Refinement, refine_posterior

    model, x, y = _refinement_case()
    loss = LossConfig(kl_weight=0.1, tip_weight=5000.0, free_bits=0.05)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    mu, logvar = model.encode(x, y)
    same_mu, same_logvar = refine_posterior(model, x, y, loss, Refinement(steps=0))
    assert torch.equal(same_mu, mu) and torch.equal(same_logvar, logvar)  # 0 steps: the encoder's posterior
    mu_star, logvar_star = refine_posterior(model, x, y, loss, Refinement(steps=30, learning_rate=0.05))
    assert torch.equal(logvar_star, logvar) and not torch.allclose(mu_star, mu)

    fk = TorchFK()

    def own_loss(z: torch.Tensor, i: int) -> float:  # datum i's training loss at z (no free bits)
        with torch.no_grad():
            return float(cvae_loss(replace(loss, free_bits=0.0), model.decode(z, y[i:i + 1]), x[i:i + 1], z,
                                   logvar[i:i + 1], fk=fk, fit_scale=model.fit_scale, prior=model.prior(y[i:i + 1]))["total"])

    for i in range(4):
        assert own_loss(mu_star[i:i + 1], i) < own_loss(mu[i:i + 1], i) - 1.0  # an untrained decoder: small gains
    # a datum's steps do not depend on the rest of its batch (Adam's moments are per element)
    alone, _ = refine_posterior(model, x[2:3], y[2:3], loss, Refinement(steps=30, learning_rate=0.05))
    torch.testing.assert_close(alone, mu_star[2:3], rtol=1e-4, atol=1e-5)
    assert all(p.grad is None for p in model.parameters())
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())


def test_the_per_datum_objective_is_the_batch_total_without_free_bits():
    model, x, y = _refinement_case()
    loss = LossConfig(kl_weight=0.1, tip_weight=5000.0, kind="task-space")
    mu, logvar = model.encode(x, y)
    with torch.no_grad():
        parts = cvae_loss(loss, model.decode(mu, y), x, mu, logvar, fk=TorchFK(), fit_scale=model.fit_scale,
                          prior=model.prior(y))
        singles = [cvae_loss(loss, model.decode(mu[i:i + 1], y[i:i + 1]), x[i:i + 1], mu[i:i + 1],
                             logvar[i:i + 1], fk=TorchFK(), fit_scale=model.fit_scale,
                             prior=model.prior(y[i:i + 1]))["total"] for i in range(4)]
    assert parts["total_each"].shape == (4,)
    torch.testing.assert_close(parts["total_each"].mean(), parts["total"])
    torch.testing.assert_close(parts["total_each"], torch.stack(singles))


def test_refinement_returns_each_datums_best_step_not_its_last():
    """A step size far too large makes Adam overshoot: the last step's code is worse than the
    encoder's, and the refinement hands back the best one it passed (the encoder's at worst)."""
    from trajectory_lib.model.inference import Refinement, refine_posterior

    model, x, y = _refinement_case()
    loss = LossConfig(kl_weight=0.1, tip_weight=5000.0)
    with torch.no_grad():
        mu, logvar = model.encode(x, y)
    fk = TorchFK()

    def objective(z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return cvae_loss(loss, model.decode(z, y), x, z, logvar, fk=fk, fit_scale=model.fit_scale,
                             prior=model.prior(y))["total_each"]

    start = objective(mu)
    wild = Refinement(steps=5, learning_rate=50.0)
    best, _ = refine_posterior(model, x, y, loss, wild)
    # the same steps by hand: the last step's code
    z = mu.clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=wild.learning_rate)
    for _ in range(wild.steps):
        parts = cvae_loss(loss, model.decode(z, y), x, z, logvar, fk=fk, fit_scale=model.fit_scale,
                          prior=model.prior(y))
        (z.grad,) = torch.autograd.grad(parts["total"] * len(z), z)
        opt.step()
    last = objective(z.detach())
    assert bool((last > start).all()), (last, start)  # the overshoot this test needs
    assert bool((objective(best) <= start).all())
    assert bool((objective(best) < last).all())
    good, _ = refine_posterior(model, x, y, loss, Refinement(steps=30, learning_rate=0.05))
    assert bool((objective(good) < start).all())


def test_refining_the_evaluations_inputs_ahead_together_gives_each_its_own_codes(monkeypatch):
    """Sampler.refine_ahead refines several inputs in shared batches (the evaluation's conditions
    together); encode then hands back, for each input, the codes it refines alone."""
    import trajectory_lib.evaluation.sampling as sampling
    from trajectory_lib.model.inference import Refinement, refine_posterior

    monkeypatch.setattr(sampling, "REFINE_BATCH", 3)  # batches that cut through the 4-command inputs
    model, x, y = _refinement_case()
    refinement = (LossConfig(kl_weight=0.1, tip_weight=5000.0), Refinement(steps=10, learning_rate=0.05))
    label = y.argmax(1).numpy()
    inputs = [(x.numpy(), label), ((x + 0.01).numpy(), label), (x.numpy(), label)]  # a repeat, refined once
    ahead = sampling.Sampler(model, np.eye(3), refinement=refinement)
    ahead.refine_ahead(inputs)
    assert len(ahead._refined) == 2
    for xi, li in inputs:
        cached = ahead.encode(xi, li)
        assert cached is ahead.encode(xi, li) and len(ahead._refined) == 2  # from the cache, not refined again
        mu, logvar = refine_posterior(model, torch.as_tensor(xi), model.one_hot(torch.as_tensor(li)), *refinement)
        torch.testing.assert_close(cached[0], mu, rtol=1e-4, atol=1e-5)
        assert torch.equal(cached[1], logvar)
    with torch.no_grad():
        assert not torch.allclose(ahead.encode(*inputs[0])[0], model.encode(x, y)[0])  # refined, not the encoder's
    plain = sampling.Sampler(model, np.eye(3))
    plain.refine_ahead(inputs)  # no refinement: nothing to do
    assert not plain._refined


def test_a_restored_fused_adamw_continues_as_the_uninterrupted_one(tmp_path):
    """load_checkpoint gives each restored moment its parameter's memory layout: the file holds
    them contiguous, the convolutions are channels-last, and the fused kernel pairs elements by
    position (mismatched, its next step moved a weight by 0.15 where it should by 1e-8)."""
    cfg = ModelConfig(latent=16, channels=(4, 8), n_steps=64, n_tasks=2)
    x = 0.5 + 0.03 * torch.randn(4, 64, 7, generator=torch.Generator().manual_seed(0))
    label = torch.tensor([0, 1, 0, 1])

    def step(model, opt):
        opt.zero_grad()
        model(x, label, generator=torch.Generator().manual_seed(1))[0].square().sum().backward()
        opt.step()

    torch.manual_seed(0)
    model = CVAE(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=0.01, fused=True)
    step(model, opt)
    ckpt = save_checkpoint(tmp_path / "checkpoint.safetensors", model, opt, {"epoch": 1})
    step(model, opt)
    torch.manual_seed(1)  # other initial weights: all of them come from the file
    again = CVAE(cfg)
    opt2 = torch.optim.AdamW(again.parameters(), lr=0.01, fused=True)
    load_checkpoint(ckpt, again, opt2, restore_rng=False)
    conv = again.encoder[0].weight
    assert not conv.is_contiguous() and opt2.state[conv]["exp_avg"].stride() == conv.stride()
    step(again, opt2)
    for (name, a), b in zip(model.state_dict().items(), again.state_dict().values()):
        assert torch.equal(a, b), name
