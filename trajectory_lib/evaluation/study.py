"""One model scored by the paper's protocol (SPEC 7) on command paths: the numbers behind every table.

For each split's command set and each input condition (clean, Gaussian, uniform noise; the
noise only on the main split; the noise sweep's levels, evaluation/config.py, path
characteristics only):

- pose characteristics at every step from ``pose_samples`` posterior samples per command
  (AP_p, RP_l, AP_beta, AP_gamma, RP_beta, RP_gamma; metrics/iso9283.py);
- path characteristics from ``path_samples`` attained paths (the first of those samples: each
  is an independent draw): time-step pairing (the paper) and, on the clean main split,
  geometric pairing (the standard), positions and orientations;
- reconstruction on the clean input: from z = mu and from sampled z.

Every random draw comes from a generator seeded by (seed, split, condition, purpose), so two
models are scored on the same noise and the same commands. Positions are reported in cm,
angles in rad (column names carry the unit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from trajectory_lib.evaluation.commands import CommandSet
from trajectory_lib.evaluation.config import EvalConfig
from trajectory_lib.evaluation.sampling import Poses, Sampler
from trajectory_lib.metrics import iso9283
from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.inference import Refinement
from trajectory_lib.core.seeding import seed_int  # one seed derivation for training, evaluation, generation

CM = 100.0  # m -> cm


@dataclass
class SampleSet:
    """What one (split, condition) generated: the dump's content (evaluation/dump.py)."""
    command: Poses  # (C, L, ...)
    pose: Poses  # (C, pose_samples, L, ...)
    path: Poses  # (C, path_samples, L, ...)
    label: np.ndarray
    key_id: list[str]
    pen: np.ndarray  # (C, L) the command's pen state


@dataclass
class ModelEvaluation:
    model: dict[str, Any]  # family, version, run_id, latent, loss, training budget
    pose_steps: dict[str, np.ndarray]  # columns, one row per (split, condition, command, step)
    paths: dict[str, np.ndarray]  # one row per (split, condition, command)
    reconstruction: dict[str, np.ndarray]  # one row per (split, command)
    samples: dict[tuple[str, str], SampleSet] = field(default_factory=dict)
    interpolation: dict[str, np.ndarray] = field(default_factory=dict)  # figure data
    figure_samples: dict[str, np.ndarray] = field(default_factory=dict)  # main split, clean: command and paths


def perturb(x: np.ndarray, condition: str, cfg: EvalConfig, rng: np.random.Generator) -> np.ndarray:
    """The command as the encoder sees it: clean, + N(0, variance), or + U(-peak, peak) (SPEC 7),
    at the condition's level (EvalConfig.noise_of)."""
    kind, level = cfg.noise_of(condition)
    if kind == "none":
        return x
    if kind == "gaussian":
        return (x + rng.normal(0.0, np.sqrt(level), x.shape)).astype(np.float32)
    return (x + rng.uniform(-level, level, x.shape)).astype(np.float32)


def evaluate_model(model: torch.nn.Module, model_info: dict[str, Any], command_sets: dict[str, CommandSet],
                   cfg: EvalConfig, keep_samples: bool = False, extras: bool = True,
                   refinement: tuple[LossConfig, Refinement] | None = None) -> ModelEvaluation:
    """Score one model on ``command_sets`` ({split: CommandSet}; the main split first).
    ``extras=False``: no geometric pairing and no interpolation (a quick score). ``refinement``:
    the posterior means are refined per command (model/inference.py) before sampling."""
    main = cfg.split
    sampler = Sampler(model, command_sets[main].canvas_R_world, cfg.batch_size, refinement)
    steps: list[dict[str, np.ndarray]] = []
    paths: list[dict[str, np.ndarray]] = []
    recon: list[dict[str, np.ndarray]] = []
    out = ModelEvaluation(model_info, {}, {}, {})
    if refinement is not None:  # every input the loop below refines, together: larger batches, the same codes
        sampler.refine_ahead([(_perturbed(cs, split, condition, cfg), cs.label)
                              for split, cs in command_sets.items()
                              for conditions in _conditions(split, cfg) for condition in conditions])
    for split, cs in command_sets.items():
        command = sampler.poses(cs.x)
        scored, swept = _conditions(split, cfg)
        for condition in scored:
            # one draw: all of it for the pose characteristics, its first path_samples as the
            # attained paths (independent draws either way; a quarter less decoding and FK)
            drawn = _draw(sampler, cs, split, condition, cfg, max(cfg.pose_samples, cfg.path_samples))
            pose = _first(drawn, cfg.pose_samples)
            path = _first(drawn, cfg.path_samples)
            steps.append(_pose_step_rows(cs, split, condition, command, pose))
            paths.append(_path_rows(cs, split, condition, command, path,
                                    cfg.geometric_window if condition == "clean" and split == main and extras
                                    else None))
            if condition == "clean":
                recon.append(_reconstruction_rows(cs, split, command, sampler, path))
                if split == main:
                    out.figure_samples = {"command_tip": command.tip, "path_tip": path.tip,
                                          "command_joints": command.joints, "path_joints": path.joints}
            if keep_samples:
                out.samples[(split, condition)] = SampleSet(command, pose, path, cs.label, cs.key_id, cs.pen)
        for condition in swept:  # path characteristics only
            path = _draw(sampler, cs, split, condition, cfg, cfg.path_samples)
            paths.append(_path_rows(cs, split, condition, command, path, None))
    out.pose_steps, out.paths, out.reconstruction = _concat(steps), _concat(paths), _concat(recon)
    if extras:
        out.interpolation = latent_interpolation(sampler, command_sets[main], cfg.interpolation_steps)
    return out


def _draw(sampler: Sampler, cs: CommandSet, split: str, condition: str, cfg: EvalConfig, n: int) -> Poses:
    """n posterior samples per command of the condition's perturbed input, as poses; the noise
    and the samples from generators seeded by (seed, split, condition): every model gets the same."""
    x_in = _perturbed(cs, split, condition, cfg)
    gen = torch.Generator(sampler.device).manual_seed(seed_int(cfg.seed, split, condition, "samples"))
    return sampler.poses(sampler.posterior(x_in, cs.label, n, gen))


def _conditions(split: str, cfg: EvalConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """A split's conditions: (scored in full, swept for the path characteristics only); the
    noise studies run on the main split, the others are scored clean."""
    if split != cfg.split:
        return ("clean",), ()
    return tuple(cfg.conditions), tuple(cfg.sweep_conditions())


def _perturbed(cs: CommandSet, split: str, condition: str, cfg: EvalConfig) -> np.ndarray:
    """The condition's perturbed commands, from a generator seeded by (seed, split, condition)."""
    return perturb(cs.x, condition, cfg, np.random.default_rng(seed_int(cfg.seed, split, condition, "noise")))


def _first(p: Poses, n: int) -> Poses:
    return Poses(p.joints[:, :n], p.tip[:, :n], p.tilt[:, :n])


def _keys(cs: CommandSet, split: str, condition: str | None, repeat: int = 1) -> dict[str, np.ndarray]:
    cols = {"split": np.repeat(np.array([split] * len(cs), dtype=object), repeat),
            "task": np.repeat(np.array([cs.tasks[k] for k in cs.label], dtype=object), repeat),
            "label": np.repeat(cs.label, repeat), "command": np.repeat(cs.index, repeat),
            "key_id": np.repeat(np.array(cs.key_id, dtype=object), repeat)}
    if condition is not None:
        cols = {"split": cols["split"], "condition": np.full(len(cs) * repeat, condition, dtype=object),
                **{k: v for k, v in cols.items() if k != "split"}}
    return cols


def _pose_characteristics(attained: Poses, command: Poses) -> dict[str, np.ndarray]:
    """Per step (C, L) from samples (C, n, L, ...): ISO 9283 7.2.1 / 7.2.2."""
    tip, tilt = np.moveaxis(attained.tip, 1, 0), np.moveaxis(attained.tilt, 1, 0)  # samples first
    return {"ap_p_cm": CM * iso9283.pose_accuracy(tip, command.tip),
            "rp_l_cm": CM * iso9283.pose_repeatability(tip),
            "ap_beta_rad": iso9283.orientation_accuracy(tilt[..., 0], command.tilt[..., 0]),
            "ap_gamma_rad": iso9283.orientation_accuracy(tilt[..., 1], command.tilt[..., 1]),
            "rp_beta_rad": iso9283.orientation_repeatability(tilt[..., 0]),
            "rp_gamma_rad": iso9283.orientation_repeatability(tilt[..., 1])}


def _pose_step_rows(cs: CommandSet, split: str, condition: str, command: Poses, pose: Poses) -> dict[str, np.ndarray]:
    L = cs.x.shape[1]
    pc = _pose_characteristics(pose, command)
    return {**_keys(cs, split, condition, L), "step": np.tile(np.arange(L), len(cs)),
            "pen_down": cs.pen.reshape(-1).astype(bool), **{k: v.reshape(-1) for k, v in pc.items()}}


def _path_rows(cs: CommandSet, split: str, condition: str, command: Poses, path: Poses, window: int | None
               ) -> dict[str, np.ndarray]:
    """Path characteristics; the geometric pairing (~10 ms a command) only where ``window`` is given."""
    pc = _pose_characteristics(path, command)  # (C, L) over the path_samples attained paths
    down = cs.pen.astype(bool)
    if window is None:
        geo = {k: np.full(len(cs), np.nan) for k in ("path_accuracy_geometric_cm", "path_repeatability_geometric_cm",
                                                     "geometric_time_step_fraction")}
    else:
        geo_points, crossed = iso9283.plane_crossings(path.tip, command.tip, window)
        geo_points = np.moveaxis(geo_points, 1, 0)
        geo = {"path_accuracy_geometric_cm": CM * iso9283.pose_accuracy(geo_points, command.tip).max(1),
               "path_repeatability_geometric_cm": CM * iso9283.pose_repeatability(geo_points).max(1),
               "geometric_time_step_fraction": 1.0 - crossed.mean(axis=(1, 2))}
    return {**_keys(cs, split, condition),
            # the paper (4.3): maxima over the steps, time-step pairing
            "path_accuracy_cm": pc["ap_p_cm"].max(1), "path_repeatability_cm": pc["rp_l_cm"].max(1),
            "path_accuracy_pen_down_cm": np.where(down, pc["ap_p_cm"], -np.inf).max(1),
            "path_repeatability_pen_down_cm": np.where(down, pc["rp_l_cm"], -np.inf).max(1),
            "mean_pose_accuracy_cm": pc["ap_p_cm"].mean(1),
            "path_ap_beta_rad": np.abs(pc["ap_beta_rad"]).max(1), "path_ap_gamma_rad": np.abs(pc["ap_gamma_rad"]).max(1),
            "path_rp_beta_rad": pc["rp_beta_rad"].max(1), "path_rp_gamma_rad": pc["rp_gamma_rad"].max(1),
            **geo,  # ISO 9283 8.2 / 8.3: geometric pairing in planes normal to the commanded path
            "worst_step": pc["ap_p_cm"].argmax(1)}


def _reconstruction_rows(cs: CommandSet, split: str, command: Poses, sampler: Sampler, path: Poses
                         ) -> dict[str, np.ndarray]:
    x_mu = sampler.from_mean(cs.x, cs.label)
    mu = sampler.poses(x_mu)
    err_mu = iso9283.norm(mu.tip - command.tip)  # (C, L)
    err_z = iso9283.norm(path.tip - command.tip[:, None])  # (C, n, L)
    return {**_keys(cs, split, None),
            "joint_mae_normalised": np.abs(x_mu - cs.x).mean(axis=(1, 2)),
            "joint_mae_rad": np.abs(mu.joints - command.joints).mean(axis=(1, 2)),
            "tip_error_mean_cm": CM * err_mu.mean(1), "tip_error_max_cm": CM * err_mu.max(1),
            "sampled_tip_error_mean_cm": CM * err_z.mean(axis=(1, 2)),
            "sampled_tip_error_max_cm": CM * err_z.max(axis=2).mean(1)}


def latent_interpolation(sampler: Sampler, cs: CommandSet, n_alpha: int) -> dict[str, np.ndarray]:
    """z = z_i + alpha (z_j - z_i) between the means of a task's first two commands (SPEC 7):
    tip paths (T, n_alpha, L, 3) for every task with two commands."""
    alphas = np.linspace(0.0, 1.0, n_alpha)
    tips, labels = [], []
    for label in range(len(cs.tasks)):
        idx = np.nonzero(cs.label == label)[0][:2]
        if len(idx) < 2:
            continue
        mu, _ = sampler.encode(cs.x[idx], cs.label[idx])
        a = torch.as_tensor(alphas, dtype=mu.dtype, device=mu.device)[:, None]
        z = mu[0] + a * (mu[1] - mu[0])
        tips.append(sampler.poses(sampler.decode(z, np.full(n_alpha, label))).tip)
        labels.append(label)
    return {"alpha": alphas, "label": np.array(labels, np.int64),
            "tip": np.stack(tips) if tips else np.zeros((0, n_alpha, cs.x.shape[1], 3))}


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
