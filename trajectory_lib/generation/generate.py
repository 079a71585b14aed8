"""Generate drawings with a trained CVAE and make them robot-ready (SPEC 8).

``generate_trajectories``: n trajectories of one task, decoded and de-normalised to radians, with
z drawn from one of five sources:

* ``prior``: z ~ p(z | y), the model's prior: N(0, I) for the paper's recipe (its generation),
  the learned per-task N(m_y, diag s_y^2) for a recipe with ``model.prior: learned`` (``fit``);
* ``test:K``: the posterior of test drawings (``from_test = K``: the task's first K command
  paths of the evaluation, evaluation/commands.py, cycled; one z ~ q(z | x, y) each);
* ``parzen`` / ``diffusion``: z from a prior fitted to the model's train codes after training
  (model/latent_prior.py: a Parzen window on the posterior means, or a latent diffusion model),
  where the decoder was trained;
* ``aggregate:K``: z ~ N(m_y, S_y), a Gaussian fitted to the posterior means of the task's first
  K train drawings (``from_aggregate = K``): ex-post density estimation (Ghosh et al. 2020, "From
  Variational to Deterministic Autoencoders", sec. 4). It samples where the decoder was trained
  when the aggregate posterior is far from N(0, I), which a KL weight below 1 allows.
A model with a pen head (model.pen_head) also returns its pen state, which repair then draws
with. ``make_robot_ready``: every trajectory through the feasibility rules
(simulation/feasibility.py) as decoded and, with repair on, again after repair
(generation/repair.py); the feasible ones time-parameterised under the Panda's limits
(export/timing.py). A drawing the check accepts as decoded but rejects after repair is exported
as decoded (``reverted``), so repair never costs a feasible drawing. Both functions are pure
functions of their inputs and the seed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from trajectory_lib.export.timing import TimedTrajectory, TimingConfig, TimingFailed, time_parameterise
from trajectory_lib.generation.repair import RepairConfig, RepairReport, repair
from trajectory_lib.core.seeding import seed_int  # one seed derivation for training, evaluation, generation
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.kinematics import BatchKinematics
from trajectory_lib.robot.panda import PandaModel, denormalise_joints
from trajectory_lib.simulation.feasibility import Feasibility, FeasibilityChecker, FeasibilityConfig, feasibility_session


@dataclass(frozen=True)
class Generated:
    task: str
    label: int
    source: str  # "prior" or "test:<K>"
    seed: int
    joints: np.ndarray  # (n, 512, 7) rad
    key_ids: list[str]  # the test drawing each one came from ("" from the prior)
    pen_down: np.ndarray | None = None  # (n, 512) bool, a pen head's state (model.pen_head); None: read from heights


@dataclass(frozen=True)
class Verdicts:
    """The check and timing of one version of the drawings (as decoded, or repaired)."""

    joints: np.ndarray  # (n, 512, 7) rad, what was checked
    feasibility: list[Feasibility]
    timed: list[TimedTrajectory | None]  # None where infeasible (or the timing failed)
    timing_errors: list[str]

    @property
    def n_feasible(self) -> int:
        """Drawings that passed every rule *and* were time-parameterised (what reaches the bag)."""
        return sum(t is not None for t in self.timed)


@dataclass(frozen=True)
class RobotReady:
    generated: Generated
    decoded: Verdicts  # the decoder's output as it is
    repaired: Verdicts | None  # after repair (None with repair off); reverted drawings as decoded
    repairs: list[RepairReport] | None
    reverted: list[bool] | None  # feasible as decoded, not after repair: exported as decoded

    @property
    def final(self) -> Verdicts:
        """What is exported: the repaired drawings with repair on, else the decoded ones."""
        return self.repaired if self.repaired is not None else self.decoded

    @property
    def feasibility(self) -> list[Feasibility]:
        return self.final.feasibility

    @property
    def timed(self) -> list[TimedTrajectory | None]:
        return self.final.timed

    @property
    def timing_errors(self) -> list[str]:
        return self.final.timing_errors

    @property
    def n_feasible(self) -> int:
        return self.final.n_feasible


@torch.no_grad()
def generate_trajectories(model: torch.nn.Module, tasks: list[str], task: str, n: int, seed: int = 0,
                          from_test: int | None = None, manifest_path: str | os.PathLike[str] | None = None,
                          from_aggregate: int | None = None, latent_prior: torch.nn.Module | None = None) -> Generated:
    """n trajectories of ``task`` (module docstring); ``from_test`` and ``from_aggregate`` need the
    dataset's manifest; with ``latent_prior`` (model/latent_prior.py) z comes from it (the source is
    its kind, ``parzen`` or ``diffusion``)."""
    if task not in tasks:
        raise ValueError(f"task {task!r} is not one of the model's tasks {tasks}")
    if from_test and from_aggregate:
        raise ValueError("give from_test or from_aggregate, not both")
    if (from_test or from_aggregate) and manifest_path is None:
        raise ValueError("from_test and from_aggregate need the dataset's manifest")
    label = tasks.index(task)
    model = model.eval()
    device = next(model.parameters()).device
    kind = latent_prior.info.get("kind", "diffusion") if latent_prior is not None else None
    salt = from_test or (f"aggregate{from_aggregate}" if from_aggregate else kind or "prior")
    gen = torch.Generator(device).manual_seed(seed_int(seed, task, salt))
    y = model.one_hot(torch.full((n,), label, device=device))
    k = model.cfg.latent
    keys = [""] * n
    if from_test:
        from trajectory_lib.evaluation.commands import choose_commands

        cs = choose_commands(manifest_path, "test", from_test)
        mine = np.nonzero(cs.label == label)[0]
        pick = mine[np.arange(n) % len(mine)]
        mu, logvar = model.encode(torch.as_tensor(cs.x[pick], device=device), y)
        z = mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen, device=device)
        keys = [cs.key_id[i] for i in pick]
        source = f"test:{from_test}"
    elif from_aggregate:
        mean, chol = aggregate_posterior(model, manifest_path, label, from_aggregate)
        eps = torch.randn((n, k), generator=gen, device=device, dtype=torch.float64)
        z = (mean + eps @ chol.T).float()
        source = f"aggregate:{from_aggregate}"
    elif latent_prior is not None:
        z = latent_prior.sample(torch.full((n,), label), gen).to(device)
        source = str(kind)
    else:
        # the model's prior p(z | y): N(0, I), or the learned conditional prior
        z = model.sample_prior(y, gen) if hasattr(model, "sample_prior") else torch.randn((n, k), generator=gen,
                                                                                          device=device)
        source = "prior"
    joints, pen_down = decode_drawings(model, z, y)
    return Generated(task, label, source, seed, joints, keys, pen_down)


@torch.no_grad()
def decode_drawings(model: torch.nn.Module, z: torch.Tensor, y: torch.Tensor) -> tuple[np.ndarray, np.ndarray | None]:
    """Codes -> (joints (n, 512, 7) rad, the pen head's pen-down state (n, 512) bool, or None for a
    model without one: repair then reads the pen from the heights)."""
    x, logit = model.decode_with_pen(z, y) if hasattr(model, "decode_with_pen") else (model.decode(z, y), None)
    pen_down = (logit > 0).cpu().numpy() if logit is not None else None
    return denormalise_joints(x.cpu().numpy().astype(np.float64)), pen_down


@torch.no_grad()
def aggregate_posterior(model: torch.nn.Module, manifest_path: str | os.PathLike[str], label: int, k: int
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean (d,), Cholesky factor (d, d)) of the Gaussian fitted to the posterior means of the
    first k train drawings of task ``label`` (float64; the covariance shrunk by 1e-4 I, which
    also keeps it positive definite when k <= d)."""
    from trajectory_lib.evaluation.commands import choose_commands

    cs = choose_commands(manifest_path, "train", k)
    mine = np.nonzero(cs.label == label)[0]
    device = next(model.parameters()).device
    y = model.one_hot(torch.full((len(mine),), label, device=device))
    mu = model.encode(torch.as_tensor(cs.x[mine], device=device), y)[0].double()
    mean = mu.mean(0)
    cov = torch.cov(mu.T).reshape(len(mean), len(mean)) if len(mine) > 1 else torch.zeros(len(mean), len(mean))
    cov = cov.to(mu) + 1e-4 * torch.eye(len(mean), dtype=torch.float64, device=device)
    return mean, torch.linalg.cholesky(cov)


def make_robot_ready(gen: Generated, robot: PandaModel, scene: SceneConfig, feasibility: FeasibilityConfig,
                     timing: TimingConfig, repair_cfg: RepairConfig = RepairConfig()) -> RobotReady:
    """Feasibility of each trajectory as decoded and (repair on) repaired, then the time
    parameterisation of the feasible ones (module docstring)."""
    with feasibility_session(robot, scene, feasibility) as checker:
        decoded = check_and_time(gen.joints, checker, timing)
        if not repair_cfg.enabled:
            return RobotReady(gen, decoded, None, None, None)
        kin = BatchKinematics(robot)
        pens = gen.pen_down if gen.pen_down is not None else [None] * len(gen.joints)
        fixed = [repair(q, kin, scene.canvas, repair_cfg, pen_down=p) if np.isfinite(q).all() else None
                 for q, p in zip(gen.joints, pens)]
        joints = np.stack([r.joints if r is not None else q for r, q in zip(fixed, gen.joints)])
        repaired = check_and_time(joints, checker, timing)
    reverted = [d.valid and not r.valid for d, r in zip(decoded.feasibility, repaired.feasibility)]
    pick = lambda a, b: [x if back else y for x, y, back in zip(a, b, reverted)]  # noqa: E731
    final = Verdicts(np.where(np.array(reverted)[:, None, None], gen.joints, joints),
                     pick(decoded.feasibility, repaired.feasibility), pick(decoded.timed, repaired.timed),
                     pick(decoded.timing_errors, repaired.timing_errors))
    reports = [r.report if r is not None else None for r in fixed]
    return RobotReady(gen, decoded, final, reports, reverted)


def check_and_time(joints: np.ndarray, checker: FeasibilityChecker, timing: TimingConfig) -> Verdicts:
    """Every trajectory through ``checker``; the feasible ones timed."""
    checks, timed, errors = [], [], []
    for q in joints:
        f = checker.check(q)
        t, err = None, ""
        if f.valid:
            try:
                t = time_parameterise(q, timing)
            except TimingFailed as exc:
                err = str(exc)
        checks.append(f)
        timed.append(t)
        errors.append(err)
    return Verdicts(np.asarray(joints), checks, timed, errors)
