"""Conditional 1-D convolutional VAE (SPEC 6; paper Section 2.2, Fig. 3).

Shapes (defaults; all derived from :class:`ModelConfig`, none hard-coded)::

    x (B, 512, 7) in [0, 1], y one-hot (B, T)
    encode: [x ; y repeated over time] (B, 7 + T, 512)
            -> Conv1d stride 2 + ReLU  x 4 -> (B, 256, 32) -> flatten
            -> [dense + ReLU if hidden] -> linear mu (B, k), linear log sigma^2 (B, k)
    reparameterize: z = mu + sigma * eps, eps ~ N(0, I)
    decode: [z ; y] -> dense + ReLU -> (B, 256, 32)
            -> ConvTranspose1d stride 2 + ReLU x 3 -> ConvTranspose1d to 7 channels -> sigmoid
            -> x_hat (B, 512, 7)

See config.py for the choices the paper leaves open.

Implementation note: each 1-D convolution runs as a Conv2d / ConvTranspose2d with a (1, k)
kernel over a (B, C, 1, L) tensor in channels-last memory format. The arithmetic is that of
Conv1d; the layout is oneDNN's native one, which saves a reorder per layer and measured
13-27 % more training samples/s on the 2-core CPU (benchmarks/train_benchmark.py). The time
axis is the image width, so weights have shape (C_out, C_in, 1, k) (transposed: (C_in, C_out, 1, k)).
Flattening before the heads (and the view after the decoder's dense layer) is step-major,
(step, channel), which is the memory order of that layout: a view, never a copy.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor, nn

from trajectory_lib.model.config import ModelConfig


class CVAE(nn.Module):
    """Encoder q(z | x, y), decoder p(x | z, y); ``forward`` returns (x_hat, mu, logvar)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.n_tasks is None:
            raise ValueError("ModelConfig.n_tasks is None: set it to the dataset's task count")
        if cfg.n_steps % cfg.stride ** len(cfg.channels):
            raise ValueError(f"n_steps {cfg.n_steps} is not divisible by stride^layers "
                             f"{cfg.stride}^{len(cfg.channels)}")
        self.cfg = cfg
        k, s = cfg.kernel, cfg.stride
        pad = (k - 1) // 2
        # ConvTranspose1d length: (L - 1) s - 2 pad + k + out_pad = s L  =>  out_pad = s - k + 2 pad
        out_pad = s - k + 2 * pad
        if not 0 <= out_pad < s:
            raise ValueError(f"kernel {k} with stride {s} cannot exactly double the length; use kernel >= stride")
        flat = cfg.channels[-1] * cfg.bottleneck_steps

        layers: list[nn.Module] = []
        c_in = cfg.n_joints + cfg.n_tasks
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, (1, k), stride=(1, s), padding=(0, pad)), nn.ReLU()]
            c_in = c
        self.encoder = nn.Sequential(*layers)
        self.encoder_dense = nn.Sequential(nn.Linear(flat, cfg.hidden), nn.ReLU()) if cfg.hidden else nn.Identity()
        head_in = cfg.hidden or flat
        self.mu = nn.Linear(head_in, cfg.latent)
        self.logvar = nn.Linear(head_in, cfg.latent)

        dense: list[nn.Module] = []
        d_in = cfg.latent + cfg.n_tasks
        if cfg.hidden:
            dense += [nn.Linear(d_in, cfg.hidden), nn.ReLU()]
            d_in = cfg.hidden
        dense += [nn.Linear(d_in, flat), nn.ReLU()]
        self.decoder_dense = nn.Sequential(*dense)
        up: list[nn.Module] = []
        widths = list(reversed(cfg.channels))
        for c_from, c_to in zip(widths, widths[1:] + [cfg.n_joints]):
            up += [nn.ConvTranspose2d(c_from, c_to, (1, k), stride=(1, s), padding=(0, pad),
                                      output_padding=(0, out_pad)), nn.ReLU()]
        up[-1] = nn.Sigmoid()  # the last layer: [0, 1] like the normalised joints (SPEC 3.5)
        self.decoder = nn.Sequential(*up)
        self.encoder.to(memory_format=torch.channels_last)
        self.decoder.to(memory_format=torch.channels_last)

    def one_hot(self, label: Tensor) -> Tensor:
        return nn.functional.one_hot(label.long(), self.cfg.n_tasks).to(self.mu.weight.dtype)

    def encode(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, n_steps, n_joints), y one-hot (B, T) -> mu, logvar (B, k)."""
        h = torch.cat([x, y[:, None, :].expand(-1, x.shape[1], -1)], dim=2)  # (B, L, 7 + T)
        h = self.encoder(h[:, None].permute(0, 3, 1, 2))  # (B, C, 1, L) in channels-last: no copy
        # flatten in memory order (step-major): a view, not a copy
        h = self.encoder_dense(h.permute(0, 2, 3, 1).reshape(len(h), -1))
        return self.mu(h), self.logvar(h)

    @staticmethod
    def reparameterize(mu: Tensor, logvar: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """z = mu + sigma * eps with eps ~ N(0, I); ``generator`` makes eps reproducible."""
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + torch.exp(0.5 * logvar) * eps

    def decode(self, z: Tensor, y: Tensor) -> Tensor:
        """z (B, k), y one-hot (B, T) -> x_hat (B, n_steps, n_joints) in (0, 1)."""
        h = self.decoder_dense(torch.cat([z, y], dim=1))
        # step-major like the encoder's flatten: a channels-last (B, C, 1, L) view, no copy
        h = h.view(len(z), 1, self.cfg.bottleneck_steps, self.cfg.channels[-1]).permute(0, 3, 1, 2)
        h = self.decoder(h)  # (B, 7, 1, L) channels-last
        return h[:, :, 0].transpose(1, 2)  # (B, L, 7), contiguous

    def forward(self, x: Tensor, label: Tensor, generator: torch.Generator | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, n_steps, n_joints), integer labels (B,) -> (x_hat, mu, logvar)."""
        y = self.one_hot(label)
        mu, logvar = self.encode(x, y)
        z = self.reparameterize(mu, logvar, generator)
        return self.decode(z, y), mu, logvar


def build_model(cfg: ModelConfig, n_tasks: int | None = None) -> CVAE:
    """A CVAE for ``cfg``, with ``n_tasks`` filled in when the config leaves it open."""
    if cfg.n_tasks is None:
        cfg = replace(cfg, n_tasks=n_tasks)
    return CVAE(cfg)
