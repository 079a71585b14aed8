"""Batched conditional generation and forward kinematics for evaluation (no per-pose loop).

A command x (normalised joints) and its label go through the encoder; z = mu + sigma eps
(eps from a seeded generator) is decoded, de-normalised and mapped by the torch FK (equal to
Pinocchio's, tests/unit/test_model.py) to pen-tip positions and pen axes, ``batch_size``
trajectories at a time. With a ``refinement`` (model/inference.py) the encoder's posterior
means are refined per command before sampling (semi-amortized inference).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import torch

from trajectory_lib.model.config import LossConfig
from trajectory_lib.model.inference import Refinement, refine_posterior
from trajectory_lib.model.torch_fk import TorchFK

# trajectories per FK call: 64 x 512 poses keep the ~40 temporaries in cache (measured on 2
# cores: 2,400 trajectories in 0.10 s at 32-128, 0.15 s at 512)
FK_BATCH = 64
# commands per refinement call: its 100 Adam steps are ~1,000 small ops each, so the 2 cores are
# better used by a few large batches (the evaluation's conditions together: Sampler.refine_ahead)
# than by 64 + 16 per condition; 1.39-1.48 x faster at 160-280, and on the CPU bit-equal (measured:
# each datum's steps do not depend on the others in its batch, but a GPU's kernels may change with
# the batch's shape; benchmarks/RESULTS.md, "Refinement batches")
REFINE_BATCH = 280


@dataclass(frozen=True)
class Poses:
    joints: np.ndarray  # (..., L, 7) rad, float32
    tip: np.ndarray  # (..., L, 3) m, world frame
    tilt: np.ndarray  # (..., L, 2) rad: (beta, gamma), metrics/iso9283.py pen_tilt_angles


class Sampler:
    """Encode / sample / decode / FK for one model, in inference mode."""

    def __init__(self, model: torch.nn.Module, canvas_R_world: np.ndarray, batch_size: int = 1024,
                 refinement: tuple[LossConfig, Refinement] | None = None):
        self.model = model.eval()
        self.device = next(model.parameters()).device
        self.fk = TorchFK().to(self.device)
        self.canvas_R_world = canvas_R_world
        self.batch_size = batch_size
        self.refinement = refinement  # (the model's training loss, the steps): refine mu per command
        # refined posteriors by input: the clean commands are sampled, then decoded from mu, with
        # the same refinement (deterministic, same batches), so it runs once
        self._refined: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def encode(self, x: np.ndarray, label: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | x, y) as (mu, logvar), in batches; mu refined when the sampler has a refinement."""
        if self.refinement is None:
            xt = torch.as_tensor(x, dtype=torch.float32, device=self.device)
            with torch.no_grad():
                return self.model.encode(xt, self.model.one_hot(torch.as_tensor(label, device=self.device)))
        key = _input_key(x, label)
        if key not in self._refined:
            self.refine_ahead([(x, label)])
        return self._refined[key]

    def refine_ahead(self, inputs: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Refine the posteriors of every (commands, labels) in ``inputs`` that :meth:`encode`
        will be asked for, together in batches of REFINE_BATCH; the same means as one by one."""
        if self.refinement is None:
            return
        todo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        for x, label in inputs:
            todo.setdefault(_input_key(x, label), (np.ascontiguousarray(x, np.float32), np.asarray(label)))
        todo = {k: v for k, v in todo.items() if k not in self._refined}
        if not todo:
            return
        xt = torch.as_tensor(np.concatenate([x for x, _ in todo.values()]), device=self.device)
        y = self.model.one_hot(torch.as_tensor(np.concatenate([lab for _, lab in todo.values()]), device=self.device))
        out = [refine_posterior(self.model, xt[i:i + REFINE_BATCH], y[i:i + REFINE_BATCH], *self.refinement, fk=self.fk)
               for i in range(0, len(xt), REFINE_BATCH)]
        mu, logvar = torch.cat([m for m, _ in out]), torch.cat([v for _, v in out])
        sizes = [len(x) for x, _ in todo.values()]
        for key, m, v in zip(todo, mu.split(sizes), logvar.split(sizes)):
            self._refined[key] = m, v

    @torch.no_grad()
    def decode(self, z: torch.Tensor, label: np.ndarray, noise: torch.Tensor | None = None) -> np.ndarray:
        """z (N, k), labels (N,) -> normalised trajectories (N, L, 7), in batches. ``noise``: the
        redrawn commands' noise level (N, 7) for a model whose decoder reads it (input_noise)."""
        y = self.model.one_hot(torch.as_tensor(label, device=self.device))
        b = self.batch_size
        out = [self.model.decode(z[i:i + b], y[i:i + b], None if noise is None else noise[i:i + b])
               for i in range(0, len(z), b)]
        return torch.cat(out).cpu().numpy()

    @torch.no_grad()
    def input_noise(self, x: np.ndarray) -> torch.Tensor | None:
        """What the model's decoder reads of the commands x (C, L, 7) besides their codes, or None."""
        return self.model.input_noise(torch.as_tensor(x, dtype=torch.float32, device=self.device))

    def posterior(self, x: np.ndarray, label: np.ndarray, n: int, generator: torch.Generator) -> np.ndarray:
        """n samples of q(z | x, y) per command, decoded: (C, L, 7) -> (C, n, L, 7) normalised."""
        mu, logvar = self.encode(x, label)
        eps = torch.randn((len(mu), n, mu.shape[1]), generator=generator, device=self.device, dtype=mu.dtype)
        z = (mu[:, None] + torch.exp(0.5 * logvar)[:, None] * eps).reshape(-1, mu.shape[1])
        noise = self.input_noise(x)
        noise = None if noise is None else noise.repeat_interleave(n, dim=0)
        return self.decode(z, np.repeat(label, n), noise).reshape(len(x), n, *x.shape[1:])

    def from_mean(self, x: np.ndarray, label: np.ndarray) -> np.ndarray:
        """Reconstruction from z = mu (no sampling): (C, L, 7) normalised."""
        mu, _ = self.encode(x, label)
        return self.decode(mu, label, self.input_noise(x))

    @torch.no_grad()
    def poses(self, x: np.ndarray) -> Poses:
        """Normalised joints (..., L, 7) -> radians, tip positions and pen tilt angles."""
        flat = torch.as_tensor(x.reshape(-1, *x.shape[-2:]), dtype=torch.float32, device=self.device)
        R_c = torch.as_tensor(self.canvas_R_world, dtype=torch.float32, device=self.device)
        q_all, tip_all, tilt_all = [], [], []
        for i in range(0, len(flat), FK_BATCH):
            q = self.fk.denormalise(flat[i:i + FK_BATCH])
            tip, R = self.fk.tip_pose(q)
            a = R[..., :, 2]  # the pen axis (flange -> tip), world frame
            # in the canvas frame, as in metrics/iso9283.pen_tilt_angles (component-wise: fast)
            ax, ay, az = (a[..., 0] * R_c[k, 0] + a[..., 1] * R_c[k, 1] + a[..., 2] * R_c[k, 2] for k in range(3))
            tilt_all.append(torch.stack([torch.atan2(ax, -az), torch.atan2(ay, -az)], dim=-1).cpu())
            q_all.append(q.cpu())
            tip_all.append(tip.cpu())
        q = torch.cat(q_all).numpy()  # float32: joints are only compared in aggregate
        tip, tilt = (torch.cat(v).numpy().astype(np.float64) for v in (tip_all, tilt_all))
        shape = x.shape[:-1]
        return Poses(q.reshape(*shape, -1), tip.reshape(*shape, 3), tilt.reshape(*shape, 2))


def _input_key(x: np.ndarray, label: np.ndarray) -> bytes:
    """What a refined posterior is cached by: the commands' float32 bytes and their labels."""
    return hashlib.sha256(np.ascontiguousarray(x, np.float32).tobytes() + np.asarray(label).tobytes()).digest()
