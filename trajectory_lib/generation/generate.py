"""Generate drawings with a trained CVAE and make them robot-ready (SPEC 8).

``generate_trajectories``: n trajectories of one task, from the prior z ~ N(0, I) or from the
posterior of test drawings (``from_test = K``: the task's first K command paths of the
evaluation, evaluation/commands.py, cycled; one z ~ q(z | x, y) each), decoded and de-normalised
to radians. ``make_robot_ready``: every trajectory through the feasibility rules
(simulation/feasibility.py); the feasible ones time-parameterised under the Panda's limits
(export/timing.py). Both are pure functions of their inputs and the seed.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from trajectory_lib.export.timing import TimedTrajectory, TimingConfig, TimingFailed, time_parameterise
from trajectory_lib.model.training import _seed_int  # one seed derivation for training and generation
from trajectory_lib.planning.scene import SceneConfig
from trajectory_lib.robot.panda import PandaModel, denormalise_joints
from trajectory_lib.simulation.feasibility import Feasibility, FeasibilityConfig, feasibility_session


@dataclass(frozen=True)
class Generated:
    task: str
    label: int
    source: str  # "prior" or "test:<K>"
    seed: int
    joints: np.ndarray  # (n, 512, 7) rad
    key_ids: list[str]  # the test drawing each one came from ("" from the prior)


@dataclass(frozen=True)
class RobotReady:
    generated: Generated
    feasibility: list[Feasibility]
    timed: list[TimedTrajectory | None]  # None where infeasible (or the timing failed)
    timing_errors: list[str]

    @property
    def n_feasible(self) -> int:
        """Drawings that passed every rule *and* were time-parameterised (what reaches the bag)."""
        return sum(t is not None for t in self.timed)


@torch.no_grad()
def generate_trajectories(model: torch.nn.Module, tasks: list[str], task: str, n: int, seed: int = 0,
                          from_test: int | None = None, manifest_path: str | os.PathLike[str] | None = None
                          ) -> Generated:
    """n trajectories of ``task`` (module docstring); ``from_test`` needs the dataset's manifest."""
    if task not in tasks:
        raise ValueError(f"task {task!r} is not one of the model's tasks {tasks}")
    label = tasks.index(task)
    model = model.eval()
    device = next(model.parameters()).device
    gen = torch.Generator(device).manual_seed(_seed_int(seed, task, from_test or "prior"))
    y = model.one_hot(torch.full((n,), label, device=device))
    k = model.cfg.latent
    keys = [""] * n
    if from_test:
        from trajectory_lib.evaluation.commands import choose_commands

        if manifest_path is None:
            raise ValueError("from_test needs the dataset's manifest")
        cs = choose_commands(manifest_path, "test", from_test)
        mine = np.nonzero(cs.label == label)[0]
        pick = mine[np.arange(n) % len(mine)]
        mu, logvar = model.encode(torch.as_tensor(cs.x[pick], device=device), y)
        z = mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen, device=device)
        keys = [cs.key_id[i] for i in pick]
        source = f"test:{from_test}"
    else:
        z = torch.randn((n, k), generator=gen, device=device)
        source = "prior"
    x = model.decode(z, y).cpu().numpy().astype(np.float64)
    return Generated(task, label, source, seed, denormalise_joints(x), keys)


def make_robot_ready(gen: Generated, robot: PandaModel, scene: SceneConfig, feasibility: FeasibilityConfig,
                     timing: TimingConfig) -> RobotReady:
    """Feasibility of each trajectory, then the time parameterisation of the feasible ones."""
    checks, timed, errors = [], [], []
    with feasibility_session(robot, scene, feasibility) as checker:
        for q in gen.joints:
            f = checker.check(q)
            checks.append(f)
            t, err = None, ""
            if f.valid:
                try:
                    t = time_parameterise(q, timing)
                except TimingFailed as exc:
                    err = str(exc)
            timed.append(t)
            errors.append(err)
    return RobotReady(gen, checks, timed, errors)
