"""Conditional 1-D convolutional VAE (SPEC 6; paper Section 2.2, Fig. 3).

Shapes (defaults; all derived from :class:`ModelConfig`, none hard-coded)::

    x (B, 512, 7) in [0, 1], y one-hot (B, T)
    encode: [x [low-passed, encoder_smoothing] ; y repeated over time [; pen-tip path, encoder_tip]
             [; log noise level per joint, encoder_noise_level]]
            (B, 7 + T [+ 3] [+ 7], 512)
            -> Conv1d stride 2 + ReLU  x 4 -> (B, 256, 32) -> flatten
            -> [dense + ReLU if hidden] -> linear mu (B, k), linear log sigma^2 (B, k)
    reparameterize: z = mu + sigma * eps, eps ~ N(0, I)
    decode: [z ; y [; log noise level per joint, decoder_noise_level]] -> dense + ReLU -> (B, 256, 32)
            -> ConvTranspose1d stride 2 + ReLU x 3 -> ConvTranspose1d to 7 channels -> sigmoid
            -> x_hat (B, 512, 7)

See config.py for the choices the paper leaves open, encoder_input.py for the fixed transforms the
encoder may read its input through (smoothing, noise level, a principal subspace).

Fit space. The network never sees the shards' values directly: ``to_fit`` maps them to the
space it is trained in, and ``decode`` maps its output back, so every caller (evaluation,
generation) passes and receives the shards' [0, 1] joints whatever the model's settings:

- ``normalization: limits`` (the paper): the identity; ``dataset``: u = (x - fit_offset) /
  fit_scale per joint, the train split's mean and std (``fit_statistics``). By the paper's
  limits the drawings fill a narrow band (per-joint spread 0.005-0.07, joint 7 constant), which
  makes coding any detail worth less than its KL (issue 20's review); LeRobot and robomimic
  normalise by dataset statistics for the same reason;
- ``residual: task_mean``: the encoder reads, and the decoder writes, u - task_mean[y], the
  residual from the train split's mean trajectory of the task (fit space);
- ``residual: pca``: the model starts as the ``pca`` baseline of its size (pca.py) and learns
  what a linear code misses. With the baseline's task means m_y, W and E (fitted on the train
  split, taken into fit space), mu = (u - m_y) E + mu_net(x, y) and the decoder writes
  m_y + z W^T + net(z, y). The networks' last layers (mu head, decoder output) start at zero,
  so at step 0 the mu-decode is the baseline's; the encoder network reads u - m_y;
- ``output: linear`` drops the sigmoid, which bounds [0, 1] only in the limits space.

The statistics are buffers: they are saved in ``model.safetensors`` with the weights.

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

import numpy as np
import torch
from torch import Tensor, nn

from trajectory_lib.model.config import ModelConfig
from trajectory_lib.model.encoder_input import gaussian_kernel, noise_channels, noise_code, noise_level, projected, smoothed
from trajectory_lib.model.torch_fk import TorchFK

# floor of a joint's fit scale, in the shards' units (0.1 % of the joint's range, ~0.5 mm at the tip)
MIN_FIT_SCALE = 1e-3
MIN_TIP_SCALE = 1e-3  # m: floor of a tip coordinate's scale (encoder_tip)


class ResBlock(nn.Module):
    """x + conv(relu(conv(relu(x)))), kernel 3, same length (pre-activation, He et al. 2016)."""

    def __init__(self, channels: int):
        super().__init__()
        self.body = nn.Sequential(nn.ReLU(), nn.Conv2d(channels, channels, (1, 3), padding=(0, 1)),
                                  nn.ReLU(), nn.Conv2d(channels, channels, (1, 3), padding=(0, 1)))
        nn.init.zeros_(self.body[-1].weight)  # starts as the identity
        nn.init.zeros_(self.body[-1].bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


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

        self.encoder, self.encoder_dense, self.mu, self.logvar = self._encoder_nets()

        dense: list[nn.Module] = []
        d_in = cfg.latent + cfg.n_tasks + (cfg.n_joints if cfg.decoder_noise_level else 0)
        if cfg.hidden:
            dense += [nn.Linear(d_in, cfg.hidden), nn.ReLU()]
            d_in = cfg.hidden
        dense += [nn.Linear(d_in, flat), nn.ReLU()]
        self.decoder_dense = nn.Sequential(*dense)
        up: list[nn.Module] = []
        widths = list(reversed(cfg.channels))
        # with blocks, the last transposed conv keeps channels[0] and a 1-step conv maps them to
        # the joints after blocks at full resolution (512 steps)
        last = cfg.channels[0] if cfg.blocks else cfg.n_joints
        for c_from, c_to in zip(widths, widths[1:] + [last]):
            up += [nn.ConvTranspose2d(c_from, c_to, (1, k), stride=(1, s), padding=(0, pad),
                                      output_padding=(0, out_pad)), nn.ReLU()]
            up += [ResBlock(c_to) for _ in range(cfg.blocks)]
        if cfg.blocks:
            up += [nn.Conv2d(last, cfg.n_joints, (1, 1)), nn.ReLU()]
        up.pop()  # the last activation: decode applies the sigmoid of output "sigmoid" (SPEC 3.5)
        self.decoder = nn.Sequential(*up)
        self.encoder.to(memory_format=torch.channels_last)
        self.decoder.to(memory_format=torch.channels_last)
        if cfg.normalization == "dataset":
            self.register_buffer("fit_offset", torch.zeros(cfg.n_joints))
            self.register_buffer("fit_scale", torch.ones(cfg.n_joints))
        d = cfg.n_steps * cfg.n_joints
        if cfg.residual in ("task_mean", "pca"):
            self.register_buffer("task_mean", torch.zeros(cfg.n_tasks, d))
        if cfg.residual == "pca":  # the linear code, fit space: decode z W^T, encode r E
            self.register_buffer("linear_W", torch.zeros(d, cfg.latent))
            self.register_buffer("linear_E", torch.zeros(d, cfg.latent))
            for last in (self.mu, [m for m in self.decoder if hasattr(m, "weight")][-1]):
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)
        if cfg.encoder_tip:  # the tip channels' standardisation (world frame, m), set by fit_statistics
            self.register_buffer("tip_offset", torch.zeros(3))
            self.register_buffer("tip_scale", torch.ones(3))
            self._fk: dict[tuple, TorchFK] = {}  # per (device, dtype); a dict, not a submodule: no weights
        if cfg.prior == "learned":  # starts as N(0, I)
            self.prior_mu = nn.Parameter(torch.zeros(cfg.n_tasks, cfg.latent))
            self.prior_logvar = nn.Parameter(torch.zeros(cfg.n_tasks, cfg.latent))
        if cfg.encoder_subspace:  # the train split's (task means, orthonormal basis U (D, m)): fit_statistics
            self.register_buffer("subspace_mean", torch.zeros(cfg.n_tasks, d))
            self.register_buffer("subspace_U", torch.zeros(d, cfg.encoder_subspace))
        if cfg.encoder_smoothing:  # fixed by the config: neither a weight nor in the weights file
            self.register_buffer("smoothing_kernel", gaussian_kernel(cfg.encoder_smoothing), persistent=False)
        if cfg.pen_head:  # built last: every other weight starts as without it (the same seeded draws)
            self.pen_decoder = self._pen_decoder()
            self.pen_decoder.to(memory_format=torch.channels_last)
        if cfg.denoising_encoder_above:  # after every other weight, for the same reason
            enc, dense, mu, logvar = self._encoder_nets()
            self.denoising = nn.ModuleDict({"encoder": enc.to(memory_format=torch.channels_last),
                                            "encoder_dense": dense, "mu": mu, "logvar": logvar})

    def _encoder_nets(self) -> tuple[nn.Sequential, nn.Module, nn.Linear, nn.Linear]:
        """q(z | x, y)'s networks: the strided convolutions, the dense layer (or the identity) and
        the mu and log sigma^2 heads."""
        cfg = self.cfg
        k, s, pad = cfg.kernel, cfg.stride, (cfg.kernel - 1) // 2
        layers: list[nn.Module] = []
        c_in = (cfg.n_joints + cfg.n_tasks + (3 if cfg.encoder_tip else 0)
                + (cfg.n_joints if cfg.encoder_noise_level else 0))
        widths = cfg.encoder_channels or cfg.channels
        for c in widths:
            layers += [nn.Conv2d(c_in, c, (1, k), stride=(1, s), padding=(0, pad)), nn.ReLU()]
            if cfg.encoder_dropout:
                layers.append(nn.Dropout(cfg.encoder_dropout))
            layers += [ResBlock(c) for _ in range(cfg.blocks)]
            c_in = c
        flat = widths[-1] * cfg.bottleneck_steps
        dense = nn.Sequential(nn.Linear(flat, cfg.hidden), nn.ReLU()) if cfg.hidden else nn.Identity()
        head_in = cfg.hidden or flat
        return nn.Sequential(*layers), dense, nn.Linear(head_in, cfg.latent), nn.Linear(head_in, cfg.latent)

    def _pen_decoder(self) -> nn.Sequential:
        """The pen head: a kernel-3 convolution and ReLU on the features the decoder's last layer
        reads, then a copy of that layer's geometry with one output channel, the pen-down logit."""
        out = self.decoder[-1]
        c = out.in_channels
        if isinstance(out, nn.ConvTranspose2d):
            logit = nn.ConvTranspose2d(c, 1, out.kernel_size, stride=out.stride, padding=out.padding,
                                       output_padding=out.output_padding)
        else:
            logit = nn.Conv2d(c, 1, out.kernel_size)
        return nn.Sequential(nn.Conv2d(c, c, (1, 3), padding=(0, 1)), nn.ReLU(), logit)

    @torch.no_grad()
    def fit_statistics(self, joint_mean: np.ndarray, joint_std: np.ndarray, task_mean: np.ndarray,
                       min_scale: float = MIN_FIT_SCALE, linear: tuple[Tensor, Tensor] | None = None) -> None:
        """Set the fit-space buffers from the train split's moments in the shards' units
        (data.split_moments): per-joint mean and std (J,), each task's mean trajectory (T, L, J).
        ``min_scale`` floors the std (joint 7 of the drawings is constant). ``residual: pca``
        also needs ``linear`` = the baseline's (W, E), (D, k) each in the shards' units (pca.py)."""
        offset = torch.as_tensor(joint_mean, dtype=torch.float64)
        scale = torch.as_tensor(joint_std, dtype=torch.float64).clamp_min(min_scale)
        if self.cfg.normalization == "dataset":
            self.fit_offset.copy_(offset)
            self.fit_scale.copy_(scale)
        if self.cfg.residual in ("task_mean", "pca"):
            self.task_mean.copy_(self.to_fit(torch.as_tensor(task_mean, dtype=torch.float64))
                                 .reshape(self.cfg.n_tasks, -1))
        if self.cfg.encoder_tip:
            fk = TorchFK(dtype=torch.float64)
            tips = fk.tip_position(fk.denormalise(torch.as_tensor(task_mean, dtype=torch.float64))).reshape(-1, 3)
            self.tip_offset.copy_(tips.mean(0))
            self.tip_scale.copy_(tips.std(0).clamp_min(MIN_TIP_SCALE))
        if self.cfg.residual == "pca":
            if linear is None:
                raise ValueError("residual 'pca' needs the baseline's linear code (pca.fit_pca_on)")
            # a residual in fit space is the shards' residual / scale, per joint (D is step-major)
            per_value = (self.fit_scale.double() if self.cfg.normalization == "dataset"
                         else torch.ones(self.cfg.n_joints, dtype=torch.float64)).repeat(self.cfg.n_steps)[:, None]
            W, E = (torch.as_tensor(a, dtype=torch.float64) for a in linear)
            self.linear_W.copy_(W / per_value)
            self.linear_E.copy_(E * per_value)

    @torch.no_grad()
    def fit_subspace(self, task_mean_flat: np.ndarray, basis: np.ndarray) -> None:
        """encoder_subspace's buffers: each task's mean trajectory (T, D) and the residuals'
        leading principal directions (D, m), orthonormal, the shards' units (pca.residual_components)."""
        self.subspace_mean.copy_(torch.as_tensor(task_mean_flat))
        self.subspace_U.copy_(torch.as_tensor(basis))

    def projected(self, x: Tensor, y: Tensor) -> Tensor:
        """x (B, L, J) projected onto the encoder_subspace (encoder_input.py)."""
        return projected(x, y, self.subspace_mean, self.subspace_U)

    def to_fit(self, x: Tensor) -> Tensor:
        """Shard values -> the space the network fits (identity for the paper's limits)."""
        if self.cfg.normalization == "dataset":
            return (x - self.fit_offset.to(x.dtype)) / self.fit_scale.to(x.dtype)
        return x

    def from_fit(self, u: Tensor) -> Tensor:
        if self.cfg.normalization == "dataset":
            return u * self.fit_scale.to(u.dtype) + self.fit_offset.to(u.dtype)
        return u

    def loss_fit_scale(self) -> Tensor | None:
        """What the loss weighs joint errors by (losses.cvae_loss ``fit_scale``): the per-joint
        scale in dataset normalisation, None under the paper's limits."""
        return self.fit_scale if self.cfg.normalization == "dataset" else None

    def _task_mean(self, y: Tensor) -> Tensor:
        """The one-hot's task mean trajectory (B, L, 7), fit space."""
        with _full_precision(y):  # a large part of every joint: not rounded under a bfloat16 autocast
            return (y @ self.task_mean.to(y.dtype)).view(len(y), self.cfg.n_steps, self.cfg.n_joints)

    def one_hot(self, label: Tensor) -> Tensor:
        return nn.functional.one_hot(label.long(), self.cfg.n_tasks).to(self.mu.weight.dtype)

    def encode(self, x: Tensor, y: Tensor, noise: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """x (B, n_steps, n_joints) as in the shards, y one-hot (B, T) -> mu, logvar (B, k).
        ``noise``: ``noise_level(x)`` when the caller has it already."""
        u = self.to_fit(x)
        if self.cfg.residual != "none":
            u = u - self._task_mean(y)
        v = u
        if self.cfg.encoder_subspace:
            v = self.to_fit(self.projected(x, y))
            if self.cfg.residual != "none":
                v = v - self._task_mean(y)
        if self.cfg.encoder_smoothing:
            v = self._smoothed(v)
        if self.cfg.encoder_clip:
            v = v.clamp(-self.cfg.encoder_clip, self.cfg.encoder_clip)
        parts = [v, y[:, None, :].expand(-1, x.shape[1], -1)]
        if self.cfg.encoder_tip:
            parts.append(self._tip_channels(x))
        sigma = noise if noise is not None else (
            self.noise_level(x) if self.cfg.encoder_noise_level or self.cfg.denoising_encoder_above else None)
        if self.cfg.encoder_noise_level:
            parts.append(self.noise_channels(x, sigma))
        h = torch.cat(parts, dim=2)  # (B, L, 7 + T [+ 3] [+ 7])
        if self.cfg.denoising_encoder_above:
            noisy = sigma.amax(dim=1) > self.cfg.denoising_encoder_above
            mu = h.new_empty(len(h), self.cfg.latent)
            logvar = h.new_empty(len(h), self.cfg.latent)
            for rows, nets in ((~noisy, (self.encoder, self.encoder_dense, self.mu, self.logvar)),
                               (noisy, tuple(self.denoising.values()))):
                if bool(rows.any()):
                    mu[rows], logvar[rows] = self._encode_with(nets, h[rows])
        else:
            mu, logvar = self._encode_with((self.encoder, self.encoder_dense, self.mu, self.logvar), h)
        if self.cfg.residual == "pca":
            with _full_precision(u):  # the linear code is most of mu
                return u.reshape(len(u), -1) @ self.linear_E.to(u.dtype) + mu, logvar
        return mu, logvar

    @staticmethod
    def _encode_with(nets: tuple[nn.Module, ...], h: Tensor) -> tuple[Tensor, Tensor]:
        """(mu, logvar) of the encoder ``nets`` (convolutions, dense, mu, logvar) for its input h (B, L, C)."""
        conv, dense, mu, logvar = nets
        h = conv(h[:, None].permute(0, 3, 1, 2))  # (B, C, 1, L) in channels-last: no copy
        # flatten in memory order (step-major): a view, not a copy
        h = dense(h.permute(0, 2, 3, 1).reshape(len(h), -1))
        with _full_precision(h):  # the code itself at the weights' precision under a bfloat16 autocast
            h = h.to(mu.weight.dtype)
            return mu(h), logvar(h)

    def _smoothed(self, u: Tensor) -> Tensor:
        return smoothed(u, self.smoothing_kernel)

    noise_level = staticmethod(noise_level)
    noise_channels = staticmethod(noise_channels)

    def _tip_channels(self, x: Tensor) -> Tensor:
        """The pen-tip path of x (B, L, 7) in the shards' units, standardised: (B, L, 3)."""
        fk = self._fk.get((x.device, x.dtype))
        if fk is None:
            fk = self._fk[(x.device, x.dtype)] = TorchFK(dtype=x.dtype).to(x.device)
        with torch.no_grad():  # an input feature: nothing trains through the kinematics
            tip = fk.tip_position(fk.denormalise(x))
        return (tip - self.tip_offset.to(x.dtype)) / self.tip_scale.to(x.dtype)

    def prior(self, y: Tensor) -> tuple[Tensor, Tensor] | None:
        """p(z | y) as (mean, logvar) (B, k) for one-hot y; None for the standard N(0, I)."""
        if self.cfg.prior != "learned":
            return None
        return y @ self.prior_mu, y @ self.prior_logvar

    def sample_prior(self, y: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """z ~ p(z | y), (B, k)."""
        eps = torch.randn((len(y), self.cfg.latent), generator=generator, device=y.device, dtype=y.dtype)
        p = self.prior(y)
        return eps if p is None else p[0] + torch.exp(0.5 * p[1]) * eps

    @staticmethod
    def reparameterize(mu: Tensor, logvar: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """z = mu + sigma * eps with eps ~ N(0, I); ``generator`` makes eps reproducible."""
        eps = torch.randn(mu.shape, generator=generator, device=mu.device, dtype=mu.dtype)
        return mu + torch.exp(0.5 * logvar) * eps

    def input_noise(self, x: Tensor) -> Tensor | None:
        """What :meth:`decode` reads of the command x (B, L, J) it redraws: its noise level (B, J)
        under ``decoder_noise_level``, else None."""
        return self.noise_level(x) if self.cfg.decoder_noise_level else None

    def decode(self, z: Tensor, y: Tensor, noise: Tensor | None = None) -> Tensor:
        """z (B, k), y one-hot (B, T) -> x_hat (B, n_steps, n_joints) as in the shards. ``noise``: the
        redrawn command's :meth:`input_noise` (B, J); None = a clean command (and new drawings)."""
        return self.decode_with_pen(z, y, noise)[0]

    def decode_with_pen(self, z: Tensor, y: Tensor, noise: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """:meth:`decode` and the pen head's pen-down logits (B, n_steps) (None without ``pen_head``)."""
        parts = [z, y]
        if self.cfg.decoder_noise_level:
            sigma = z.new_zeros(len(z), self.cfg.n_joints) if noise is None else noise.to(z.dtype)
            parts.append(noise_code(sigma))  # (B, J), as the encoder reads it
        h = self.decoder_dense(torch.cat(parts, dim=1))
        # step-major like the encoder's flatten: a channels-last (B, C, 1, L) view, no copy
        h = h.view(len(z), 1, self.cfg.bottleneck_steps, self.cfg.channels[-1]).permute(0, 3, 1, 2)
        for layer in self.decoder[:-1]:
            h = layer(h)
        # the pen head reads the features without training them: the joints are fitted as without it
        pen = self.pen_decoder(h.detach())[:, 0, 0] if self.cfg.pen_head else None  # (B, L)
        out = self.decoder[-1]
        with _full_precision(h):  # bfloat16 would round the joints to 3 digits (~4e-4 rad: the tip error's scale)
            h = out(h.to(out.weight.dtype))  # (B, 7, 1, L) channels-last
        u = h[:, :, 0].transpose(1, 2)  # (B, L, 7), contiguous
        if self.cfg.output == "sigmoid":
            u = torch.sigmoid(u)
        if self.cfg.residual != "none":
            u = u + self._task_mean(y)
        if self.cfg.residual == "pca":
            with _full_precision(z):  # the linear code's path is most of x_hat
                u = u + (z @ self.linear_W.t().to(z.dtype)).view_as(u)
        return self.from_fit(u), pen

    def forward(self, x: Tensor, label: Tensor, generator: torch.Generator | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, n_steps, n_joints), integer labels (B,) -> (x_hat, mu, logvar)."""
        x_hat, _, mu, logvar = self.forward_with_pen(x, label, generator)
        return x_hat, mu, logvar

    def forward_with_pen(self, x: Tensor, label: Tensor, generator: torch.Generator | None = None
                         ) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
        """:meth:`forward` with the pen head's logits: (x_hat, pen logits or None, mu, logvar)."""
        y = self.one_hot(label)
        noise = self.input_noise(x)  # computed once, read by both ends
        mu, logvar = self.encode(x, y, noise)
        z = self.reparameterize(mu, logvar, generator)
        x_hat, pen = self.decode_with_pen(z, y, noise)
        return x_hat, pen, mu, logvar


def _full_precision(t: Tensor) -> torch.autocast:
    """A block that runs at the weights' precision under a training loop's bfloat16 autocast
    (loop.precision); a no-op otherwise: the float32 computation is unchanged."""
    return torch.autocast(t.device.type, enabled=False)


def build_model(cfg: ModelConfig, n_tasks: int | None = None) -> CVAE:
    """A CVAE for ``cfg``, with ``n_tasks`` filled in when the config leaves it open."""
    if cfg.n_tasks is None:
        cfg = replace(cfg, n_tasks=n_tasks)
    return CVAE(cfg)
