"""Training recipes: the catalog's recipes, fit space, schedules, free bits, the pca baseline's algebra."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from trajectory_lib.core.config import ConfigError
from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig, TrainSection, recipes
from trajectory_lib.model.cvae import CVAE
from trajectory_lib.model.losses import cvae_loss, kl_per_unit
from trajectory_lib.model.pca import PCAConfig, PCAModel
from trajectory_lib.model.training import schedule, tip_temperature_at

ROOT = Path(__file__).resolve().parents[2]
SMALL = ModelConfig(latent=16, channels=(8, 16, 32, 64), n_tasks=3)


def _catalog_train() -> dict:
    return yaml.safe_load((ROOT / "data_catalog.yaml").read_text())["train"]


def test_recipes_override_the_paper_sections_and_unknown_ones_are_one_line_errors():
    train = _catalog_train()
    paper = TrainSection.from_dict(train, recipe="paper")
    assert paper == TrainSection.from_dict({k: v for k, v in train.items() if k not in ("recipe", "recipes")})
    assert paper.loop.optimizer == "rmsprop" and paper.model.normalization == "limits" and paper.loss.free_bits == 0
    fit = TrainSection.from_dict(train)  # the catalog's default recipe
    assert train["recipe"] == "fit" and fit.model.normalization == "dataset" and fit.loop.optimizer == "adamw"
    assert fit.loop.max_steps > 0 and fit.loop.monitor == "val_tip_max"
    assert TrainSection.from_dict(train, recipe="task-space").loss.kind == "task-space"
    assert {"paper", "task-space", "fit"} <= set(recipes(train))
    for data, recipe, message in (
            (train, "nope", "train recipe 'nope': must be one of"),
            ({**train, "recipes": {"x": {"loop": {"optimizer": "sgd"}}}}, "x", "train.loop.optimizer = 'sgd'"),
            ({**train, "recipes": {"x": {"model": {"output": "tanh"}}}}, "x", "train.model.output = 'tanh'"),
            ({**train, "recipes": {"x": {"optimiser": {}}}}, "x", "unknown sections of train recipe 'x'")):
        with pytest.raises(ConfigError, match=message.replace("(", r"\(")) as exc:
            TrainSection.from_dict(data, recipe=recipe)
        assert "\n" not in str(exc.value)


def test_a_recipe_overrides_by_latent_size_only_at_that_size():
    train = _catalog_train()
    by_size = {k: TrainSection.from_dict(train, recipe="fit", latent=k).model for k in (16, 32, 64, 128)}
    assert {k: m.latent for k, m in by_size.items()} == {16: 16, 32: 32, 64: 64, 128: 128}
    assert by_size[128].residual == "pca" and {by_size[k].residual for k in (16, 32, 64)} == {"none"}
    assert TrainSection.from_dict(train, recipe="paper", latent=128).model.residual == "none"
    for by_latent, message in (({100: {"model": {}}}, "by_latent key 100 must be one of"),
                               ({128: {"model": {"residual": "x"}}}, "train.model.residual = 'x'"),
                               ({128: {"optimiser": {}}}, "unknown sections of train recipe 'x' by_latent 128")):
        with pytest.raises(ConfigError, match=message) as exc:
            TrainSection.from_dict({**train, "recipes": {"x": {"by_latent": by_latent}}}, recipe="x", latent=128)
        assert "\n" not in str(exc.value)


def _fitted(cfg: ModelConfig, seed: int = 0) -> tuple[CVAE, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    mean, std = rng.uniform(0.2, 0.8, 7), rng.uniform(0.005, 0.07, 7)
    std[6] = 0.0  # a constant joint, as joint 7 of the drawings: floored
    task_mean = rng.uniform(0.2, 0.8, (3, 512, 7))
    model = CVAE(cfg)
    model.fit_statistics(mean, std, task_mean)
    return model, mean, std, task_mean


def test_fit_space_is_undone_at_decode():
    cfg = ModelConfig(**{**SMALL.__dict__, "normalization": "dataset", "residual": "task_mean", "output": "linear"})
    model, mean, std, task_mean = _fitted(cfg)
    x = torch.rand(4, 512, 7)
    assert torch.allclose(model.from_fit(model.to_fit(x)), x, atol=1e-6)
    assert torch.allclose(model.fit_scale[:6].double(), torch.as_tensor(std[:6]), rtol=1e-6)
    assert float(model.fit_scale[6]) == pytest.approx(1e-3)  # the floor
    # a network whose output is zero decodes to the task's mean trajectory, in the shards' units
    last = [m for m in model.decoder if isinstance(m, torch.nn.ConvTranspose2d)][-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    label = torch.tensor([0, 2, 1])
    out = model.decode(torch.randn(3, 16), model.one_hot(label))
    assert torch.allclose(out.double(), torch.as_tensor(task_mean[[0, 2, 1]]), atol=1e-5)
    # the statistics are part of the weights
    assert {"fit_offset", "fit_scale", "task_mean"} <= set(model.state_dict())
    assert not {"fit_offset", "task_mean"} & set(CVAE(SMALL).state_dict())  # the paper's model: unchanged


def test_paper_model_output_stays_in_unit_interval_and_linear_head_does_not():
    torch.manual_seed(0)
    x = torch.rand(2, 512, 7)
    y = torch.nn.functional.one_hot(torch.tensor([0, 1]), 3).float()
    assert CVAE(SMALL).decode(torch.randn(2, 16) * 50, y).abs().max() <= 1.0
    lin = CVAE(ModelConfig(**{**SMALL.__dict__, "output": "linear", "blocks": 1}))
    assert lin.decode(torch.randn(2, 16), y).shape == x.shape


def test_schedule_warms_up_decays_to_zero_and_ramps_the_kl():
    cfg = TrainConfig(learning_rate=1e-3, lr_schedule="warmup_cosine", warmup_steps=10)
    lrs = [schedule(cfg, LossConfig(kl_warmup_steps=100), s, 110)[0] for s in range(110)]
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert lrs[10] == pytest.approx(1e-3) and lrs[-1] < 1e-6 and all(a >= b for a, b in zip(lrs[9:], lrs[10:]))
    assert lrs[60] == pytest.approx(0.5e-3)  # half way through the cosine
    kls = [schedule(cfg, LossConfig(kl_warmup_steps=100), s, 110)[1] for s in (0, 49, 99, 105)]
    assert kls == pytest.approx([0.01, 0.5, 1.0, 1.0])
    assert schedule(TrainConfig(), LossConfig(), 7, 100) == (1e-3, 1.0)  # the paper: constant, KL 1 from step 0


def test_tip_temperature_falls_geometrically_from_its_start_to_its_end_and_is_constant_without_a_start():
    cfg = LossConfig(tip_weight=1.0, tip_temperature=0.00125, tip_temperature_start=0.005)
    ts = [tip_temperature_at(cfg, s, 101) for s in range(101)]
    assert ts[0] == pytest.approx(0.005) and ts[-1] == pytest.approx(0.00125)
    assert ts[50] == pytest.approx((0.005 * 0.00125) ** 0.5)  # half way: the geometric mean
    assert all(a > b for a, b in zip(ts, ts[1:])) and tip_temperature_at(cfg, 500, 101) == pytest.approx(0.00125)
    assert {tip_temperature_at(LossConfig(tip_temperature=0.003), s, 101) for s in (0, 50, 100)} == {0.003}


def test_free_bits_floor_each_unit_and_the_plain_kl_is_reported():
    mu = torch.tensor([[0.0, 2.0], [0.0, 2.0]])
    logvar = torch.zeros(2, 2)
    x = torch.zeros(2, 512, 7)
    per_unit = kl_per_unit(mu, logvar)
    assert per_unit.tolist() == pytest.approx([0.0, 2.0])
    plain = cvae_loss(LossConfig(), x, x, mu, logvar)
    floored = cvae_loss(LossConfig(free_bits=0.5), x, x, mu, logvar)
    assert float(plain["kl"]) == float(floored["kl"]) == pytest.approx(2.0)
    assert float(floored["total"]) == pytest.approx(2.5) and float(plain["total"]) == pytest.approx(2.0)
    half = cvae_loss(LossConfig(), x, x, mu, logvar, kl_scale=0.5)
    assert float(half["total"]) == pytest.approx(1.0)
    # fit_scale divides the errors of recon per joint; mae stays in the shards' units
    x_hat = x + 0.01
    scale = torch.full((7,), 0.1)
    parts = cvae_loss(LossConfig(), x_hat, x, mu, logvar, fit_scale=scale)
    assert float(parts["mae"]) == pytest.approx(0.01) and float(parts["recon"]) == pytest.approx(0.1 * 3584, rel=1e-4)


def test_tip_softmax_lies_between_mean_and_max():
    from trajectory_lib.model.torch_fk import TorchFK

    fk = TorchFK()
    torch.manual_seed(1)
    x = 0.5 + 0.01 * torch.randn(3, 512, 7)
    x_hat = x + 0.003 * torch.randn(3, 512, 7)
    mu, logvar = torch.zeros(3, 4), torch.zeros(3, 4)
    d = fk.tip_distances(x_hat, x)
    for t in (0.001, 0.01):
        parts = cvae_loss(LossConfig(tip_weight=1.0, tip_temperature=t), x_hat, x, mu, logvar, fk)
        assert float(d.mean(1).mean()) <= float(parts["tip_smax"]) <= float(d.amax(1).mean())
    sharp = cvae_loss(LossConfig(tip_weight=1.0, tip_temperature=1e-5), x_hat, x, mu, logvar, fk)
    assert float(sharp["tip_smax"]) == pytest.approx(float(d.amax(1).mean()), rel=0.05)


def test_ppca_posterior_mean_is_the_shrunk_projection():
    """Tipping & Bishop: with W = U (L - s^2)^1/2, mu = M^-1 W^T r and W mu = U diag(1 - s^2/L) U^T r."""
    rng = np.random.default_rng(0)
    d, k = 3584, 4
    U, _ = np.linalg.qr(rng.normal(size=(d, k)))
    lam, s2 = np.array([4.0, 3.0, 2.0, 1.0]), 0.5
    model = PCAModel(PCAConfig(latent=k, n_tasks=2))
    with torch.no_grad():
        model.task_mean.copy_(torch.as_tensor(rng.normal(size=(2, d))))
        model.W.copy_(torch.as_tensor(U * np.sqrt(lam - s2)))
        model.E.copy_(torch.as_tensor(U * (np.sqrt(lam - s2) / lam)))
        model.post_logvar.copy_(torch.as_tensor(np.log(s2 / lam)))
    r = rng.normal(size=(1, d))
    label = torch.tensor([1])
    y = model.one_hot(label)
    x = torch.as_tensor(r + model.task_mean[1].numpy()).float().reshape(1, 512, 7)
    mu, logvar = model.encode(x, y)
    expected = (U * (1 - s2 / lam)) @ (U.T @ r[0])
    got = model.decode(mu, y).double().reshape(-1) - model.task_mean[1].double()
    assert np.allclose(got.numpy(), expected, atol=1e-4)
    assert torch.allclose(logvar[0].double(), torch.as_tensor(np.log(s2 / lam)), atol=1e-6)
    assert math.isclose(float(mu.norm()), float(np.linalg.norm((np.sqrt(lam - s2) / lam) * (U.T @ r[0]))), rel_tol=1e-4)


def test_an_ema_decay_of_1_is_refused_at_load_in_one_line(tmp_path, capsys, monkeypatch):
    """ema_decay 1 keeps the initial weights forever: the catalog is refused when loaded (exit 2),
    before any command works; a value below 1 loads."""
    from flows.cli import main

    for bad in (1.0, 1):
        raw = yaml.safe_load((ROOT / "data_catalog.yaml").read_text())
        fit = raw["train"]["recipes"]["fit"]
        raw["train"]["recipes"]["fit"] = {**fit, "loop": {**fit.get("loop", {}), "ema_decay": bad}}
        path = tmp_path / "catalog.yaml"
        path.write_text(yaml.safe_dump(raw))
        monkeypatch.setenv("TRAJECTORY_CATALOG", str(path))
        assert main(["run", "train", "--latent", "16", "--data-root", str(tmp_path / "data")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"train.loop.ema_decay = {bad!r}: must be a number in [0, 1)" in err[0], err
    assert not (tmp_path / "data").exists()
    assert TrainSection.from_dict({**_catalog_train(), "loop": {**_catalog_train()["loop"], "ema_decay": 0.999}},
                                  recipe="paper").loop.ema_decay == 0.999


def test_stroke_term_counts_the_pen_down_steps_only():
    """stroke = mean tip distance over the target's steps within stroke_height of its lowest tip:
    an error on the other steps (the transits) costs nothing, one on them costs its mean."""
    from trajectory_lib.model.torch_fk import TorchFK

    fk = TorchFK()
    torch.manual_seed(2)
    x = 0.5 + 0.02 * torch.randn(2, 512, 7)
    _, height, _ = fk.tip_distances_and_heights(x, x)
    down = height <= height.amin(dim=1, keepdim=True) + 0.005
    assert 0 < int(down.sum()) < down.numel()
    mu, logvar = torch.zeros(2, 4), torch.zeros(2, 4)
    cfg = LossConfig(stroke_weight=10.0)
    transits_off = x + 0.01 * torch.randn(2, 512, 7) * (~down)[..., None]
    parts = cvae_loss(cfg, transits_off, x, mu, logvar, fk)
    assert float(parts["stroke"]) < 1e-6 < float(fk.tip_distances(transits_off, x).mean())
    strokes_off = x + 0.01 * torch.randn(2, 512, 7)
    parts = cvae_loss(cfg, strokes_off, x, mu, logvar, fk)
    d = fk.tip_distances(strokes_off, x)
    want = torch.stack([d[b][down[b]].mean() for b in range(2)]).mean()
    assert float(parts["stroke"]) == pytest.approx(float(want), rel=1e-5)
    plain = cvae_loss(LossConfig(), strokes_off, x, mu, logvar, fk)
    assert float(parts["total"] - plain["total"]) == pytest.approx(10.0 * float(want), rel=1e-4)


def test_pen_hinge_costs_a_hovering_stroke_and_a_sunken_transit_only():
    """pen = mean over steps of (h_hat - surface - below)+ on pen-down steps and (surface + above -
    h_hat)+ on pen-up ones: zero for the target itself (down on the surface, up 30 mm over it)."""
    from trajectory_lib.model.torch_fk import TorchFK

    fk = TorchFK()
    torch.manual_seed(3)
    x = 0.5 + 0.05 * torch.randn(2, 512, 7)
    _, height, _ = fk.tip_distances_and_heights(x, x)
    surface = height.amin(dim=1, keepdim=True)
    cfg = LossConfig(pen_weight=1.0, stroke_height=0.005, pen_down_below=0.004, pen_up_from=0.025, pen_up_above=0.024)
    mu, logvar = torch.zeros(2, 4), torch.zeros(2, 4)
    x_hat = x + 0.01 * torch.randn(2, 512, 7)
    _, _, h_hat = fk.tip_distances_and_heights(x_hat, x)
    down = height <= surface + 0.005
    up = height >= surface + 0.025
    assert down.any() and up.any()
    want = (((h_hat - surface - 0.004).clamp_min(0) * down + (surface + 0.024 - h_hat).clamp_min(0) * up).mean())
    parts = cvae_loss(cfg, x_hat, x, mu, logvar, fk)
    assert float(parts["pen"]) == pytest.approx(float(want), rel=1e-5) and float(want) > 0
    exact = cvae_loss(LossConfig(pen_weight=1.0, pen_down_below=0.005, pen_up_above=0.0), x, x, mu, logvar, fk)
    assert float(exact["pen"]) == 0.0  # the target: its down steps within 5 mm, its up ones above the surface
