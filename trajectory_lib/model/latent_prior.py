"""Priors over a trained CVAE's codes, fitted after training with the decoder frozen: where the
decoder was trained, instead of the holes a single Gaussian per task leaves (issue: the prior
draws scribbles).

The aggregate posterior of task y, q(z | y) = mean over its train drawings x of q(z | x, y), is
where the decoder learned to draw. A diagonal Gaussian p(z | y) covers it and much else; the
decoder never saw codes there (Hoffman & Johnson 2016, "ELBO surgery"; Dai & Wipf 2019,
"Diagnosing and enhancing VAE models"). Fitted after training, on codes z ~ q(z | x, y) of the
train split:

* :class:`LatentDiffusion`: a small conditional denoising diffusion model over z (Ho et al.
  2020, "Denoising diffusion probabilistic models", eq. 14 loss and Algorithm 2 sampling; over a
  VAE's codes as in Vahdat et al. 2021, LSGM, and Wehenkel & Louppe 2021, "Diffusion priors in
  variational autoencoders"), an MLP predicting the noise from [z_t, t, y], with
  classifier-free guidance (Ho & Salimans 2022, eq. 6: the task dropped from 10 % of the
  training codes; ``guidance`` w mixes (1 + w) eps(z, y) - w eps(z)). The codes are
  standardised per dimension before, and back after.

* :class:`ParzenPrior`: a Parzen-window (kernel) density on the posterior means of the task's
  train drawings, bandwidth r_y: z = mu(x_i, y) + r_y eps for a random train drawing i of the
  task (Parzen 1962; an ex-post density as in Ghosh et al. 2020, "From variational to
  deterministic autoencoders", sec. 4; a VampPrior whose pseudo-inputs are the train drawings,
  Tomczak & Welling 2018, with a fixed width). Small r redraws train drawings, large r falls
  into the holes between them. r_y = ``PARZEN_SCALE`` x the task's code spacing
  (:func:`code_spacing`), so that the window shrinks as the codes get denser, as a kernel
  density's bandwidth does with n (Silverman 1986, sec. 3.4); scale 1.0 was chosen on val on two
  datasets (docs/experiments.md point 21; a fixed r = 0.3 before, point 18).

Saved as ``latent_prior.safetensors`` (the diffusion MLP's state_dict, ``code_mean``,
``code_std``; or the Parzen prior's ``means``, ``labels`` and per-task ``bandwidths``) with a ``latent_prior.json``
sidecar (format, kind, config, the model's run id, train codes, seconds).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

FORMAT = "trajectory_lib.latent_prior/1"


@dataclass(frozen=True)
class DiffusionConfig:
    width: int = 256
    depth: int = 3
    steps: int = 1000  # diffusion steps T
    train_steps: int = 4000
    batch_size: int = 256
    learning_rate: float = 1e-3
    samples_per_drawing: int = 4  # codes z ~ q(z | x, y) drawn from each train drawing's posterior
    uncond_fraction: float = 0.1  # codes trained without their task (classifier-free guidance)
    guidance: float = 0.0  # w at sampling
    sample_steps: int = 100  # strided DDPM sampling (Nichol & Dhariwal 2021, sec. 4)
    seed: int = 0


def _cosine_alpha_bar(steps: int) -> Tensor:
    """Nichol & Dhariwal 2021, eq. 17 (s = 0.008), clipped as in their sec. 3.2."""
    t = torch.linspace(0, 1, steps + 1, dtype=torch.float64)
    f = torch.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    ab = (f / f[0])[1:]
    return ab.clamp(1e-5, 1.0)


class _EpsNet(nn.Module):
    def __init__(self, latent: int, n_tasks: int, cfg: DiffusionConfig):
        super().__init__()
        self.n_tasks = n_tasks
        layers: list[nn.Module] = []
        d = latent + 32 + n_tasks + 1  # z_t, time features, one-hot task, "no task" flag
        for _ in range(cfg.depth):
            layers += [nn.Linear(d, cfg.width), nn.SiLU()]
            d = cfg.width
        self.body = nn.Sequential(*layers, nn.Linear(d, latent))

    def forward(self, z: Tensor, t: Tensor, label: Tensor, drop: Tensor) -> Tensor:
        freqs = torch.exp(torch.linspace(0, math.log(1000), 16, device=z.device))
        ang = t[:, None].float() / 1000 * freqs[None] * 2 * math.pi
        y = nn.functional.one_hot(label, self.n_tasks).float() * (~drop)[:, None]
        return self.body(torch.cat([z, torch.sin(ang), torch.cos(ang), y, drop[:, None].float()], 1))


class LatentDiffusion(nn.Module):
    def __init__(self, latent: int, n_tasks: int, cfg: DiffusionConfig = DiffusionConfig()):
        super().__init__()
        self.cfg, self.latent = cfg, latent
        self.eps = _EpsNet(latent, n_tasks, cfg)
        self.register_buffer("alpha_bar", _cosine_alpha_bar(cfg.steps).float())
        self.register_buffer("code_mean", torch.zeros(latent))
        self.register_buffer("code_std", torch.ones(latent))
        self.info: dict = {}

    def fit(self, codes: Tensor, labels: Tensor, progress: Callable[[int, int, float], None] | None = None
            ) -> "LatentDiffusion":
        cfg = self.cfg
        start = time.perf_counter()
        torch.manual_seed(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed + 1)
        self.code_mean.copy_(codes.mean(0))
        self.code_std.copy_(codes.std(0).clamp_min(1e-6))
        x0 = (codes - self.code_mean) / self.code_std
        opt = torch.optim.Adam(self.eps.parameters(), lr=cfg.learning_rate)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.learning_rate, total_steps=cfg.train_steps)
        self.train()
        for step in range(cfg.train_steps):
            i = torch.randint(0, len(x0), (cfg.batch_size,), generator=gen)
            t = torch.randint(0, cfg.steps, (cfg.batch_size,), generator=gen)
            noise = torch.randn((cfg.batch_size, self.latent), generator=gen)
            ab = self.alpha_bar[t][:, None]
            zt = ab.sqrt() * x0[i] + (1 - ab).sqrt() * noise
            drop = torch.rand(cfg.batch_size, generator=gen) < cfg.uncond_fraction
            loss = ((self.eps(zt, t, labels[i], drop) - noise) ** 2).mean()  # Ho et al. 2020, eq. 14
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            if progress and (step + 1) % 500 == 0:
                progress(step + 1, cfg.train_steps, float(loss.detach()))
        self.eval()
        self.info = {"format": FORMAT, "kind": "diffusion", "config": asdict(cfg), "train_codes": int(len(codes)),
                     "seconds": round(time.perf_counter() - start, 2)}
        return self

    @torch.no_grad()
    def sample(self, label: Tensor, generator: torch.Generator, guidance: float | None = None) -> Tensor:
        """Codes (n, latent) for tasks ``label`` (n,): strided ancestral sampling over
        ``sample_steps`` of the T steps (the posterior variance of the strided chain)."""
        cfg = self.cfg
        w = cfg.guidance if guidance is None else guidance
        n = len(label)
        ts = torch.linspace(cfg.steps - 1, 0, cfg.sample_steps).round().long()
        z = torch.randn((n, self.latent), generator=generator)
        keep = torch.zeros(n, dtype=torch.bool)
        drop = torch.ones(n, dtype=torch.bool)
        for j, t in enumerate(ts):
            ab = self.alpha_bar[t]
            ab_prev = self.alpha_bar[ts[j + 1]] if j + 1 < len(ts) else torch.tensor(1.0)
            tt = torch.full((n,), int(t))
            eps = self.eps(z, tt, label, keep)
            if w:
                eps = (1 + w) * eps - w * self.eps(z, tt, label, drop)
            x0 = ((z - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-6, 6)
            if j + 1 == len(ts):
                z = x0
                break
            beta = 1 - ab / ab_prev
            mean = (ab_prev.sqrt() * beta / (1 - ab)) * x0 + ((1 - beta).sqrt() * (1 - ab_prev) / (1 - ab)) * z
            var = beta * (1 - ab_prev) / (1 - ab)
            z = mean + var.sqrt() * torch.randn(z.shape, generator=generator)
        return z * self.code_std + self.code_mean


@torch.no_grad()
def train_codes(model: nn.Module, x: np.ndarray, label: np.ndarray, per_drawing: int, seed: int,
                batch: int = 256) -> tuple[Tensor, Tensor]:
    """Codes z ~ q(z | x, y), ``per_drawing`` from each drawing's posterior (a sample of the
    aggregate posterior), with their labels."""
    gen = torch.Generator().manual_seed(seed)
    zs, ys = [], []
    model.eval()
    for s in range(0, len(x), batch):
        xb = torch.as_tensor(x[s:s + batch])
        lb = torch.as_tensor(label[s:s + batch])
        mu, logvar = model.encode(xb, model.one_hot(lb))
        for _ in range(per_drawing):
            zs.append(mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen))
            ys.append(lb)
    return torch.cat(zs).float(), torch.cat(ys).long()


WEIGHTS, SIDECAR = "latent_prior.safetensors", "latent_prior.json"
KINDS = ("parzen", "diffusion")
PARZEN_SCALE = 1.0  # bandwidth / the task's code spacing, chosen on val (docs/experiments.md point 21)


def code_spacing(codes: Tensor) -> float:
    """The median distance from each code to its nearest other one, per latent dimension (over
    sqrt(k), the length of a N(0, I) draw): the scale the Parzen bandwidth is measured in. NaN
    for fewer than two codes."""
    if len(codes) < 2:
        return float("nan")
    d = torch.cdist(codes.double(), codes.double())
    d.fill_diagonal_(float("inf"))
    return float(d.min(1).values.median()) / codes.shape[1] ** 0.5


def spacing_bandwidths(means: Tensor, labels: Tensor, scale: float = PARZEN_SCALE) -> Tensor:
    """Per task (0 .. max label): ``scale`` x the code spacing of its codes; a task with a single
    code gets the (lower) median of the others' (it has no spacing of its own)."""
    n_tasks = int(labels.max()) + 1 if len(labels) else 0
    spacing = torch.tensor([code_spacing(means[labels == k]) for k in range(n_tasks)], dtype=torch.float64)
    known = spacing[~spacing.isnan()]
    if not len(known):
        raise ValueError("a Parzen prior needs two train codes of some task to measure their spacing")
    return (scale * torch.where(spacing.isnan(), known.median(), spacing)).float()


class ParzenPrior(nn.Module):
    """z = mu_i + r_y eps, i a random train drawing of task y (module docstring); ``bandwidth``
    one width for every task or one per task (n_tasks,)."""

    def __init__(self, means: Tensor, labels: Tensor, bandwidth: float | Tensor):
        super().__init__()
        self.register_buffer("means", means.float())
        self.register_buffer("labels", labels.long())
        widths = torch.as_tensor(bandwidth, dtype=torch.float32)
        if widths.ndim == 0:
            widths = widths.expand(int(labels.max()) + 1 if len(labels) else 1).clone()
        self.register_buffer("bandwidths", widths)
        self.latent = int(means.shape[1])
        self.info: dict = {}

    @torch.no_grad()
    def sample(self, label: Tensor, generator: torch.Generator, bandwidth: float | None = None) -> Tensor:
        """``bandwidth``: one width for this call instead of the tasks' own."""
        out = torch.empty((len(label), self.latent))
        for k in label.unique():
            where = torch.nonzero(label == k)[:, 0]
            mine = torch.nonzero(self.labels == k)[:, 0]
            if not len(mine):
                raise ValueError(f"task {int(k)} has no train codes in this prior")
            r = float(self.bandwidths[k]) if bandwidth is None else bandwidth
            pick = mine[torch.randint(0, len(mine), (len(where),), generator=generator)]
            out[where] = self.means[pick] + r * torch.randn((len(where), self.latent), generator=generator)
        return out


def fit_for(model: nn.Module, manifest_path: str, cfg: DiffusionConfig = DiffusionConfig(),
            progress: Callable[[str], None] | None = None, kind: str = "diffusion",
            bandwidth_scale: float = PARZEN_SCALE) -> nn.Module:
    """The prior of one trained CVAE from the codes of its train split, the CVAE untouched:
    ``diffusion`` (``samples_per_drawing`` codes from each posterior, the model fitted to them) or
    ``parzen`` (the posterior means, each task's bandwidth ``bandwidth_scale`` x its code spacing)."""
    if kind not in KINDS:
        raise ValueError(f"latent prior kind {kind!r}: must be one of {list(KINDS)}")
    from trajectory_lib.model.data import ShardBatches

    xs, ys = [], []
    with ShardBatches(manifest_path, "train", 256) as data:
        tasks = list(data.tasks)
        for x, label in data.epoch(0, 0, shuffle=False):
            xs.append(x.numpy())
            ys.append(label.numpy())
    if not xs:
        raise ValueError(f"{manifest_path}: the train split is empty; a latent prior needs train codes")
    if kind == "parzen":
        with torch.no_grad():
            x, y = np.concatenate(xs), np.concatenate(ys)
            means = torch.cat([model.encode(torch.as_tensor(x[s:s + 256]), model.one_hot(torch.as_tensor(y[s:s + 256])))[0]
                               for s in range(0, len(x), 256)])
        labels = torch.as_tensor(y)
        widths = spacing_bandwidths(means, labels, bandwidth_scale)
        parzen = ParzenPrior(means, labels, widths)
        parzen.info = {"format": FORMAT, "kind": kind, "config": {"bandwidth_scale": bandwidth_scale},
                       "bandwidths": dict(zip(tasks, [round(float(w), 4) for w in widths])), "train_codes": len(y),
                       "tasks": tasks}
        return parzen
    codes, labels = train_codes(model, np.concatenate(xs), np.concatenate(ys), cfg.samples_per_drawing, cfg.seed)
    say = (lambda s, n, loss: progress(f"latent diffusion prior: step {s}/{n}, loss {loss:.3f}")) if progress else None
    prior = LatentDiffusion(codes.shape[1], len(tasks), cfg).fit(codes, labels, say)
    prior.info.update(kind=kind, tasks=tasks)
    return prior


def save(prior: nn.Module, folder: str | os.PathLike[str], extra: dict | None = None) -> Path:
    """``latent_prior.safetensors`` + ``latent_prior.json`` (module docstring), whole or absent."""
    import json
    import shutil

    from safetensors.torch import save_file

    out = Path(folder)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in prior.state_dict().items()}, tmp / WEIGHTS)
    n_tasks = prior.eps.n_tasks if isinstance(prior, LatentDiffusion) else len(prior.info["tasks"])
    (tmp / SIDECAR).write_text(json.dumps({**prior.info, "latent": prior.latent, "n_tasks": n_tasks,
                                           **(extra or {})}, indent=2))
    if out.exists():  # made meanwhile by another process from the same inputs
        shutil.rmtree(tmp)
        return out
    os.replace(tmp, out)
    return out


def load(folder: str | os.PathLike[str]) -> nn.Module:
    import json

    from safetensors.torch import load_file

    folder = Path(folder)
    info = json.loads((folder / SIDECAR).read_text())
    if info.get("format") != FORMAT:
        raise ValueError(f"{folder}: not a latent prior of format {FORMAT} ({info.get('format')!r})")
    state = load_file(folder / WEIGHTS)
    if info.get("kind", "diffusion") == "parzen":
        # a prior saved before per-task widths: its one fixed width
        prior = ParzenPrior(state["means"], state["labels"], state.get("bandwidths", info["config"].get("bandwidth")))
    else:
        prior = LatentDiffusion(info["latent"], info["n_tasks"], DiffusionConfig(**info["config"]))
        prior.load_state_dict(state)
    prior.info = info
    return prior.eval()
