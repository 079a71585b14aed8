"""Two CVAE trainings on 2 cores: one at a time with 2 threads, or both at once with 1 thread each.

    python benchmarks/train_parallel.py --manifest DATA/05_model_input/shards/simplified/manifest.json \
        [--epochs 4] [--rounds 3]

Trains latent 16 and latent 64 for a fixed number of epochs (no early stopping) both ways, each
round in both orders, and prints the median wall time of each way and their ratio. The train
flow uses whichever is faster here (flows/train.py).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from trajectory_lib.model.config import LossConfig, ModelConfig, TrainConfig  # noqa: E402
from trajectory_lib.model.training import train  # noqa: E402

LATENTS = (16, 64)


def one(manifest: str, latent: int, epochs: int, threads: int) -> float:
    loop = replace(TrainConfig(), epochs=epochs, patience=10**6, threads=threads, progress=False)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        train(ModelConfig(latent=latent), LossConfig(), loop, manifest, out)
    return time.perf_counter() - t0


def sequential(manifest: str, epochs: int) -> float:
    t0 = time.perf_counter()
    for k in LATENTS:
        one(manifest, k, epochs, threads=2)
    return time.perf_counter() - t0


def parallel(manifest: str, epochs: int) -> float:
    import multiprocessing

    t0 = time.perf_counter()
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        list(pool.map(one, [manifest] * 2, LATENTS, [epochs] * 2, [1, 1]))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    times: dict[str, list[float]] = {"sequential, 2 threads": [], "parallel, 2 x 1 thread": []}
    for r in range(args.rounds):
        ways = list(times.items()) if r % 2 == 0 else list(reversed(times.items()))
        for name, out in ways:
            out.append((sequential if name.startswith("seq") else parallel)(args.manifest, args.epochs))
            print(f"round {r + 1}: {name}: {out[-1]:.1f} s", flush=True)
    seq, par = (statistics.median(v) for v in times.values())
    print(f"\n{'way':28} {'median s':>9}   (latent {LATENTS}, {args.epochs} epochs each, {args.rounds} rounds)")
    for name, v in times.items():
        print(f"{name:28} {statistics.median(v):9.1f}")
    print(f"{'parallel / sequential':28} {par / seq:9.2f}")


if __name__ == "__main__":
    main()
