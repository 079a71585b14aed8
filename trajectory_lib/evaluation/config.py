"""Evaluation settings (SPEC 7): the ``evaluate`` section of ``data_catalog.yaml``.

The defaults are the paper's protocol: 10 command paths per task from the test split, 30
posterior samples per command for the pose characteristics and 10 attained paths for the path
characteristics; input noise as the paper's robustness study (Gaussian with variance 0.01, so
sigma 0.1; uniform with peak 0.01), added to the normalised command and not clipped (the
encoder sees exactly the perturbed input). Beyond the paper, the noise sweep scores both noise
kinds at each of ``noise_sweep``'s levels (path characteristics only), conditions named
``<kind>_<level>`` (``gaussian_0.001``); a level equal to the paper's is its condition.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from trajectory_lib.core.config import ConfigError, check_range, reject_unknown

CONDITIONS = ("clean", "gaussian", "uniform")  # input perturbations of the command path
NOISE_KINDS = ("gaussian", "uniform")  # a Gaussian's level is its variance, a uniform's its peak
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
    # the noise sweep's levels (variance / peak) on the main split, both kinds; () = off
    noise_sweep: tuple[float, ...] = (1e-4, 1e-3, 3e-3, 1e-2)

    def noise_of(self, condition: str) -> tuple[str, float]:
        """(kind, level) of a condition: ("none", 0) for clean, the paper's levels for
        "gaussian" / "uniform", the named level for a sweep condition."""
        if condition == "clean":
            return "none", 0.0
        if condition == "gaussian":
            return "gaussian", self.gaussian_variance
        if condition == "uniform":
            return "uniform", self.uniform_peak
        kind, _, level = condition.partition("_")
        if kind not in NOISE_KINDS or not level:
            raise ValueError(f"condition {condition!r}")
        return kind, float(level)

    def sweep_conditions(self) -> list[str]:
        """The sweep's conditions not already scored as one of ``conditions``."""
        have = {self.noise_of(c) for c in self.conditions}
        return [f"{kind}_{level:g}" for kind in NOISE_KINDS for level in self.noise_sweep
                if (kind, float(level)) not in have]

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
        if "noise_sweep" in d:
            d["noise_sweep"] = tuple(d["noise_sweep"] or ())
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in d["noise_sweep"]):
                raise ConfigError(f"evaluate.noise_sweep = {list(d['noise_sweep'])}: positive numbers (variance, peak)")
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
