"""Differentiable batched forward kinematics of the Panda + pen (SPEC 2), in torch.

The same chain as robot/kinematics.py (numpy), from PandaModel's own joint placements; tests
check it equals Pinocchio to 1e-6 m in float64. Every Panda joint rotates about its local z::

    o_R_i = o_R_{i-1} R_fix_i Rz(q_i),      o_p_i = o_p_{i-1} + o_R_{i-1} t_i

Speed: the task-space loss runs this over B x 512 poses every step, and a chain of 4 x 4
products per pose tripled a training step. Here a rotation is kept as its three world
columns, each a (3, N) tensor (N poses along the fast axis), and every product with a
constant placement is unrolled into column combinations at construction time: the Panda's
R_fix are +-90 degree turns about x, so o_R_{i-1} R_fix_i is a relabelling (and sign) of
columns, and only the rotation about z costs arithmetic,
``[b0, b1, b2] Rz(q) = [c b0 + s b1, c b1 - s b0, b2]``. Coefficients within 1e-9 of 0 or +-1
(the URDF's rpy 1.57079632679 leaves 5e-12 residues) are snapped, which moves the tip by
< 1e-9 m. The only Python loop is the 7 joints; ~40 elementwise ops per FK. Measured
(benchmarks/train_benchmark.py, latent 64, batch 64, 2 threads): a task-space training step
takes 1.2x the paper-loss step; through a chain of 4 x 4 products it took 2.7x.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from trajectory_lib.robot.panda import PAPER_LOWER, PAPER_UPPER, PandaModel

_SNAP = 1e-9


def _snap(v: float) -> float:
    for target in (0.0, 1.0, -1.0):
        if abs(v - target) < _SNAP:
            return target
    return float(v)


def _combine(coeffs: Sequence[float], cols: Sequence[Tensor]) -> Tensor | None:
    """sum_m coeffs[m] * cols[m], skipping zeros and multiplications by +-1 (None if all 0)."""
    out = None
    for a, col in zip(coeffs, cols):
        if a == 0.0:
            continue
        term = col if a == 1.0 else (-col if a == -1.0 else a * col)
        out = term if out is None else out + term
    return out


class TorchFK(nn.Module):
    """Pen-tip pose of joint configurations in radians (world = robot base frame)."""

    def __init__(self, robot: PandaModel | None = None, dtype: torch.dtype = torch.float32):
        super().__init__()
        robot = robot or PandaModel()
        # constants as Python floats: unrolled into the op sequence, work on any device/dtype
        self._R = [[[_snap(v) for v in row] for row in Ri] for Ri in robot.joint_R.tolist()]
        self._t = [[_snap(v) for v in ti] for ti in robot.joint_t.tolist()]
        self._tip_R = [[_snap(v) for v in row] for row in robot.tip_R.tolist()]
        self._tip_t = [_snap(v) for v in robot.tip_t.tolist()]
        # the paper's limits: x in [0, 1] -> radians (SPEC 3.5), as (7, 1) for the (7, N) layout
        self.register_buffer("lower", torch.as_tensor(PAPER_LOWER, dtype=dtype)[:, None])
        self.register_buffer("span", torch.as_tensor(PAPER_UPPER - PAPER_LOWER, dtype=dtype)[:, None])

    def _chain(self, q: Tensor) -> tuple[list[Tensor], Tensor]:
        """World columns of joint frame 7's rotation, each (3, N), and its origin (3, N)
        for q (7, N) radians."""
        c, s = torch.cos(q).unbind(0), torch.sin(q).unbind(0)
        eye = torch.eye(3, dtype=q.dtype, device=q.device)
        cols: list[Tensor] = [eye[:, m, None] for m in range(3)]  # o_R_0 = I, broadcast over N
        p: Tensor = torch.zeros(3, 1, dtype=q.dtype, device=q.device)
        for i, (R_fix, t) in enumerate(zip(self._R, self._t)):
            dp = _combine(t, cols)  # o_R_{i-1} t_i
            if dp is not None:
                p = p + dp
            b = [_combine([R_fix[m][j] for m in range(3)], cols) for j in range(3)]  # o_R_{i-1} R_fix_i
            b = [torch.zeros_like(cols[0]) if v is None else v for v in b]
            cols = [c[i] * b[0] + s[i] * b[1], c[i] * b[1] - s[i] * b[0], b[2]]
        return cols, p

    def _tip_columns(self, q_t: Tensor) -> Tensor:
        cols, p = self._chain(q_t)
        dp = _combine(self._tip_t, cols)
        return p if dp is None else p + dp  # (3, N)

    @staticmethod
    def _to_t(q: Tensor) -> Tensor:
        """(..., 7) -> contiguous (7, N): the poses along the fast axis."""
        return q.reshape(-1, q.shape[-1]).t().contiguous()

    def denormalise(self, x: Tensor) -> Tensor:
        """Normalised joints in [0, 1] (..., 7) -> radians."""
        return self.lower[:, 0] + x * self.span[:, 0]

    def tip_position(self, q: Tensor) -> Tensor:
        """Pen-tip position (..., 3) of q (..., 7) radians."""
        return self._tip_columns(self._to_t(q)).t().reshape(*q.shape[:-1], 3)

    def tip_pose(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Pen-tip position (..., 3) and rotation (..., 3, 3); its z column is the pen axis."""
        cols, p = self._chain(self._to_t(q))
        dp = _combine(self._tip_t, cols)
        tip = p if dp is None else p + dp
        tcols = [_combine([self._tip_R[m][j] for m in range(3)], cols) for j in range(3)]
        R = torch.stack([torch.zeros_like(cols[0]) if v is None else v for v in tcols], dim=1)  # (3, 3, N)
        shape = q.shape[:-1]
        return tip.t().reshape(*shape, 3), R.permute(2, 0, 1).reshape(*shape, 3, 3)

    def tip_distances(self, x_hat: Tensor, x: Tensor) -> Tensor:
        """Pen-tip distance (m) at every step between normalised trajectories x_hat and x
        (..., 7) -> (...). The target carries no gradient: its FK runs without building a graph."""
        return self.tip_distances_and_heights(x_hat, x)[0]

    def tip_distances_and_heights(self, x_hat: Tensor, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`tip_distances`, the target's and x_hat's pen-tip heights (world z, m) at every step."""
        tip_hat = self._tip_columns(self.lower + self._to_t(x_hat) * self.span)
        with torch.no_grad():
            tip = self._tip_columns(self.lower + self._to_t(x) * self.span)
        # clamp: a finite (zero) gradient where both tips coincide (d sqrt / d0 is infinite)
        d = (tip_hat - tip).square().sum(dim=0).clamp_min(1e-18).sqrt().reshape(x.shape[:-1])
        return d, tip[2].reshape(x.shape[:-1]), tip_hat[2].reshape(x.shape[:-1])

    def tip_distance(self, x_hat: Tensor, x: Tensor) -> Tensor:
        """Mean pen-tip distance (m) between normalised trajectories x_hat and x (..., 7)."""
        return self.tip_distances(x_hat, x).mean()

    def forward(self, q: Tensor) -> Tensor:
        return self.tip_position(q)
