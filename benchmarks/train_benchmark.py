"""Training benchmark: samples/s streaming vs preloaded, train() vs a bare loop, loss-term cost.

    python benchmarks/train_benchmark.py --manifest PATH [--latents 16,32,64,128] [--repeats 3]
                                         [--threads 2] [--steps 24]

1. For each latent size, batch 64, paper loss, 2 threads:
   a. streaming vs preloaded: one model trains on interleaved batches of the train split drawn
      from the stream copy (``ShardBatches(stream_copy=...)``, what a streamed training reads),
      from the LZF shards themselves (h5py decode per batch) and from memory (``preload=True``); each
      batch's time (read + forward + loss + backward + RMSprop) is recorded, and samples/s is 64
      over the median batch time. Alternating batches of one process is the fair comparison
      on a shared machine (separate runs differ by more than the read cost).
   b. ``train()`` itself (the library's loop, streaming, progress off): samples/s of its
      second epoch (EpochMetrics.samples_per_s), against
   c. the reference: the straightforward CVAE of equal size (nn.Conv1d layout, dense heads,
      mirrored decoder), bare loop on in-memory tensors.
2. One training step (batch 64, data in memory) at latent 64 with the paper loss, the
   task-space loss (torch_fk.py), and the task-space loss through a naive FK (a chain of
   4 x 4 homogeneous products per pose, as first tried): step time and ratio to the paper loss.

Medians over ``--repeats`` (per-batch and per-step: over all of them); the configurations are
interleaved within each repeat so that drift in machine load hits them alike. On a shared
2-core machine run it when nothing else runs: an oversubscribed OpenMP pool slows steps 10-100x.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig  # noqa: E402
from trajectory_lib.model.cvae import CVAE  # noqa: E402
from trajectory_lib.model.data import ShardBatches  # noqa: E402
from trajectory_lib.model.losses import cvae_loss  # noqa: E402
from trajectory_lib.model.torch_fk import TorchFK  # noqa: E402
from trajectory_lib.model.training import train  # noqa: E402
from trajectory_lib.robot.panda import PandaModel  # noqa: E402


class NaiveFK(TorchFK):
    """The first attempt, for comparison: 4 x 4 homogeneous transforms chained per pose."""

    def __init__(self) -> None:
        super().__init__()
        robot = PandaModel()
        T = torch.zeros(8, 4, 4)
        T[:7, :3, :3] = torch.as_tensor(robot.joint_R, dtype=torch.float32)
        T[:7, :3, 3] = torch.as_tensor(robot.joint_t, dtype=torch.float32)
        T[7, :3, :3] = torch.as_tensor(robot.tip_R, dtype=torch.float32)
        T[7, :3, 3] = torch.as_tensor(robot.tip_t, dtype=torch.float32)
        T[:, 3, 3] = 1
        self.register_buffer("T", T)

    def tip_distance(self, x_hat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        def tip(q: torch.Tensor) -> torch.Tensor:
            q = q.reshape(-1, 7)
            c, s = torch.cos(q), torch.sin(q)
            M = torch.eye(4).expand(len(q), 4, 4)
            for i in range(7):
                Rz = torch.zeros(len(q), 4, 4)
                Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1] = c[:, i], -s[:, i], s[:, i], c[:, i]
                Rz[:, 2, 2] = Rz[:, 3, 3] = 1
                M = M @ self.T[i] @ Rz
            return (M @ self.T[7])[:, :3, 3]

        lo, span = self.lower[:, 0], self.span[:, 0]
        return (tip(lo + x_hat * span) - tip(lo + x * span)).norm(dim=-1).mean()


class StraightforwardCVAE(torch.nn.Module):
    """The anchor, at equal model size: nn.Conv1d / nn.ConvTranspose1d in the default layout,
    dense heads, mirrored decoder (what NOTES.md measured at ~1,300 samples/s)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        nn, k, s = torch.nn, cfg.kernel, cfg.stride
        pad = (k - 1) // 2
        chans = [cfg.n_joints + cfg.n_tasks, *cfg.channels]
        enc: list[torch.nn.Module] = []
        for a, b in zip(chans, chans[1:]):
            enc += [nn.Conv1d(a, b, k, stride=s, padding=pad), nn.ReLU()]
        self.enc = nn.Sequential(*enc, nn.Flatten())
        flat = cfg.channels[-1] * cfg.bottleneck_steps
        self.mu, self.logvar = nn.Linear(flat, cfg.latent), nn.Linear(flat, cfg.latent)
        self.dense = nn.Sequential(nn.Linear(cfg.latent + cfg.n_tasks, flat), nn.ReLU())
        back = [*reversed(cfg.channels), cfg.n_joints]
        dec: list[torch.nn.Module] = []
        for a, b in zip(back, back[1:]):
            dec += [nn.ConvTranspose1d(a, b, k, stride=s, padding=pad, output_padding=s - k + 2 * pad), nn.ReLU()]
        self.dec = nn.Sequential(*dec[:-1], nn.Sigmoid())
        self.cfg = cfg

    def forward(self, x: torch.Tensor, label: torch.Tensor) -> tuple[torch.Tensor, ...]:
        y = torch.nn.functional.one_hot(label, self.cfg.n_tasks).float()
        h = self.enc(torch.cat([x.transpose(1, 2), y[:, :, None].expand(-1, -1, x.shape[1])], 1))
        mu, logvar = self.mu(h), self.logvar(h)
        z = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        h = self.dense(torch.cat([z, y], 1)).view(len(x), self.cfg.channels[-1], -1)
        return self.dec(h).transpose(1, 2), mu, logvar


def reference_rate(latent: int, n_tasks: int, steps: int) -> float:
    """Bare loop of the straightforward CVAE on random tensors in memory (no data reading)."""
    torch.manual_seed(0)
    model = StraightforwardCVAE(ModelConfig(latent=latent, n_tasks=n_tasks))
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-3)
    x, label = torch.rand(64, 512, 7), torch.randint(0, n_tasks, (64,))
    return 64 / statistics.median(step_times(model, opt, [(x, label)] * steps, LossConfig(), TorchFK())[2:])


def timed_epochs(model: CVAE, opt: torch.optim.Optimizer, sources: dict[str, ShardBatches], epoch: int
                 ) -> dict[str, tuple[list[float], list[float]]]:
    """Per source, (read seconds, read + step seconds) of every full batch of one epoch, the
    sources' batches interleaved one by one (so that machine load hits them alike)."""
    out: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in sources}
    its = {name: src.epoch(0, epoch) for name, src in sources.items()}
    while its:
        for name in list(its):
            t0 = time.perf_counter()
            batch = next(its[name], None)
            if batch is None:
                del its[name]
                continue
            t1 = time.perf_counter()
            step_times(model, opt, [batch], LossConfig(), None)  # the paper loss needs no FK
            if len(batch[0]) == 64:
                out[name][0].append(t1 - t0)
                out[name][1].append(time.perf_counter() - t0)
    return out


def epoch_rate(manifest: str, latent: int, preload: bool | str, threads: int, tmp: Path) -> float:
    out = tmp / f"l{latent}-{preload}-{time.perf_counter_ns()}"
    loop = TrainConfig(epochs=2, threads=threads, device="cpu", preload=preload, progress=False)
    # the second epoch: steady state (the first also pays for new shapes, e.g. the last batch)
    return train(ModelConfig(latent=latent), LossConfig(), loop, manifest, out, resume=False).history[1].samples_per_s


def step_times(model: torch.nn.Module, opt: torch.optim.Optimizer, batches: list, loss: LossConfig,
               fk: TorchFK | None) -> list[float]:
    """Seconds of each training step (forward, loss, backward, RMSprop)."""
    out = []
    for x, label in batches:
        t0 = time.perf_counter()
        x_hat, mu, logvar = model(x, label)
        parts = cvae_loss(loss, x_hat, x, mu, logvar, fk)
        opt.zero_grad(set_to_none=True)
        parts["total"].backward()
        opt.step()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--latents", default="16,32,64,128")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=24, help="training steps per loss-term measurement")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    latents = [int(v) for v in args.latents.split(",")]
    print(f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs, manifest {args.manifest}")

    n_tasks = len(ShardBatches(args.manifest, "train").tasks)
    batch_t: dict[tuple[int, str], list[float]] = {}
    read_t: dict[str, list[float]] = {"copy": [], "shards": [], "pre": []}
    rates: dict[tuple[int, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        sources = {"copy": ShardBatches(args.manifest, "train", 64, stream_copy=Path(tmp) / "copy"),
                   "shards": ShardBatches(args.manifest, "train", 64),
                   "pre": ShardBatches(args.manifest, "train", 64, preload=True)}
        epoch_rate(args.manifest, latents[0], True, args.threads, Path(tmp))  # warm-up (imports, oneDNN)
        for latent in latents:
            torch.manual_seed(0)
            model = CVAE(ModelConfig(latent=latent, n_tasks=n_tasks))
            opt = torch.optim.RMSprop(model.parameters(), lr=1e-3, alpha=0.9, eps=1e-7)
            timed_epochs(model, opt, {"pre": sources["pre"]}, 0)  # warm-up
            for r in range(args.repeats):
                for mode, (reads, totals) in timed_epochs(model, opt, sources, r + 1).items():
                    batch_t.setdefault((latent, mode), []).extend(totals)
                    read_t[mode].extend(reads)
                rates.setdefault((latent, "train"), []).append(
                    epoch_rate(args.manifest, latent, "auto", args.threads, Path(tmp)))  # the default
                rates.setdefault((latent, "ref"), []).append(reference_rate(latent, n_tasks, args.steps))
    print(f"\n1. training samples/s, batch 64, paper loss, {args.threads} threads (medians; {args.repeats} repeats)")
    print("   streaming (stream copy, the default) / shards (LZF decode per batch) / preloaded: one model,")
    print("   interleaved batches, 64 / median batch time (read + step)")
    print("   train(): the library's loop as configured by default (preload: auto), 2nd epoch; reference:")
    print("   a straightforward Conv1d CVAE of")
    print("   equal size, bare loop on in-memory tensors")
    print(f"{'latent':>6} {'params':>10} {'streaming':>10} {'shards':>8} {'preloaded':>10} {'stream/pre':>10} "
          f"{'shards/pre':>10} {'train()':>8} {'reference':>10} {'train/ref':>9}")
    for latent in latents:
        c, h, p = (64 / statistics.median(batch_t[(latent, m)]) for m in ("copy", "shards", "pre"))
        t, r = (statistics.median(rates[(latent, m)]) for m in ("train", "ref"))
        n = sum(q.numel() for q in CVAE(ModelConfig(latent=latent, n_tasks=n_tasks)).parameters())
        print(f"{latent:>6} {n:>10,} {c:>10.0f} {h:>8.0f} {p:>10.0f} {c / p:>10.1%} {h / p:>10.1%} {t:>8.0f} "
              f"{r:>10.0f} {t / r:>9.1%}")
    print("   batch read (median): " + ", ".join(f"{name} {1000 * statistics.median(read_t[m]):.2f} ms" for m, name in
                                                 (("copy", "stream copy"), ("shards", "shards"), ("pre", "preloaded"))))

    src = ShardBatches(args.manifest, "train", 64, preload=True)
    batches = [b for b, _ in zip(src.epoch(0, 1), range(args.steps)) if len(b[0]) == 64]
    variants = {"paper": (LossConfig(), TorchFK()), "task-space": (LossConfig(kind="task-space"), TorchFK()),
                "task-space, naive 4x4 FK": (LossConfig(kind="task-space"), NaiveFK())}
    times: dict[str, list[float]] = {k: [] for k in variants}
    torch.manual_seed(0)
    model = CVAE(ModelConfig(latent=64, n_tasks=len(src.tasks)))
    opt = torch.optim.RMSprop(model.parameters(), lr=1e-3, alpha=0.9, eps=1e-7)
    step_times(model, opt, batches[:3], LossConfig(kind="task-space"), TorchFK())  # warm-up
    for _ in range(args.repeats):
        for name, (loss, fk) in variants.items():
            times[name] += step_times(model, opt, batches, loss, fk)
    print(f"\n2. one training step, latent 64, batch 64, data in memory (median over {args.repeats} x "
          f"{len(batches)} steps, interleaved)")
    base = statistics.median(times["paper"])
    print(f"{'loss':<26} {'ms/step':>8} {'samples/s':>10} {'vs paper':>9}")
    for name in variants:
        t = statistics.median(times[name])
        print(f"{name:<26} {1000 * t:>8.1f} {64 / t:>10.0f} {t / base:>9.2f}x")


if __name__ == "__main__":
    main()
