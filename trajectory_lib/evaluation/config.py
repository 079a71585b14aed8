"""Evaluation settings (SPEC 7): the ``evaluate`` section of ``data_catalog.yaml``.

The defaults are the paper's protocol: 10 command paths per task from the test split, 30
posterior samples per command for the pose characteristics and 10 attained paths for the path
characteristics; input noise as the paper's robustness study (Gaussian with variance 0.01, so
sigma 0.1; uniform with peak 0.01), added to the normalised command and not clipped (the
encoder sees exactly the perturbed input).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from trajectory_lib.core.config import ConfigError, check_range, reject_unknown

CONDITIONS = ("clean", "gaussian", "uniform")  # input perturbations of the command path
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class EvalConfig:
    commands_per_task: int = 10  # command paths per task (the paper: 10)
    pose_samples: int = 30  # posterior samples per command for the pose characteristics (paper: 30)
    path_samples: int = 10  # attained paths per command for the path characteristics (paper: 10)
    split: str = "test"  # where the command paths come from
    compare_split: str | None = "train"  # the same summary on this split's commands (fit vs generalisation)
    conditions: tuple[str, ...] = CONDITIONS  # clean plus the noise studies (on `split` only)
    gaussian_variance: float = 0.01  # of the noise added to the normalised input (paper)
    uniform_peak: float = 0.01  # U(-peak, peak) added to the normalised input (paper)
    geometric_window: int = 32  # steps searched for a plane crossing (metrics/iso9283.py)
    interpolation_steps: int = 8  # alpha values of the latent interpolation figure
    batch_size: int = 64  # trajectories per decode batch (2,400 decode in 0.34 s at 64, 0.50 s at 1024)
    seed: int = 0  # command choice is by key_id hash; the posterior noise is drawn from this seed
    # > 0: each CVAE is also scored with its posterior means refined by this many Adam steps on
    # the datum's own training loss (model/inference.py, semi-amortized inference), as a second
    # family "<family>+refined" beside the encoder's own (the paper's protocol). 0: off
    refine_steps: int = 0
    refine_learning_rate: float = 0.05  # Adam's step on the codes, latent units

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "EvalConfig":
        d = dict(d or {})
        reject_unknown(d, {f.name for f in fields(cls)}, "evaluate keys", show_allowed=True)
        ranges = {"commands_per_task": (int, 1, None, False), "pose_samples": (int, 2, None, False),
                  "path_samples": (int, 2, None, False), "gaussian_variance": (float, 0.0, None, False),
                  "uniform_peak": (float, 0.0, None, False), "geometric_window": (int, 1, None, False),
                  "interpolation_steps": (int, 2, None, False), "batch_size": (int, 1, None, False),
                  "seed": (int, 0, None, False), "refine_steps": (int, 0, None, False),
                  "refine_learning_rate": (float, 0.0, None, True)}
        for k, v in d.items():
            check_range("evaluate", k, v, ranges)
        if "conditions" in d:
            d["conditions"] = tuple(d["conditions"])
            bad = [c for c in d["conditions"] if c not in CONDITIONS]
            if bad or "clean" not in d["conditions"]:
                raise ConfigError(f"evaluate.conditions = {list(d['conditions'])}: 'clean' plus any of {list(CONDITIONS)}")
        for k in ("split", "compare_split"):
            if k in d and d[k] is not None and d[k] not in SPLIT_NAMES:
                raise ConfigError(f"evaluate.{k} = {d[k]!r}: must be one of {list(SPLIT_NAMES)}")
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
