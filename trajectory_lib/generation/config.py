"""Generation settings: the ``generate`` section of ``data_catalog.yaml`` (SPEC 8)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from trajectory_lib.core.config import ConfigError, check_range, reject_unknown
from trajectory_lib.export.timing import TimingConfig
from trajectory_lib.simulation.feasibility import FeasibilityConfig


@dataclass(frozen=True)
class GenerateConfig:
    n: int = 16  # drawings per run
    seed: int = 0
    feasibility: FeasibilityConfig = FeasibilityConfig()
    timing: TimingConfig = TimingConfig()

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "GenerateConfig":
        d = dict(d or {})
        reject_unknown(d, {"n", "seed", "feasibility", "timing"}, "generate keys", show_allowed=True)
        for k in ("n", "seed"):
            if k in d:
                check_range("generate", k, d[k], {"n": (int, 1, None, False), "seed": (int, 0, None, False)})
        feas = dict(d.get("feasibility") or {})
        reject_unknown(feas, {f.name for f in fields(FeasibilityConfig)}, "generate.feasibility keys", show_allowed=True)
        for k, v in feas.items():
            check_range("generate.feasibility", k, v, {f.name: (float, 0.0, None, True) for f in fields(FeasibilityConfig)})
        tim = dict(d.get("timing") or {})
        reject_unknown(tim, {f.name for f in fields(TimingConfig)}, "generate.timing keys", show_allowed=True)
        for k in ("velocity_limits", "acceleration_limits"):
            if k in tim:
                v = tim[k]
                if not isinstance(v, list) or len(v) != 7 or not all(isinstance(x, (int, float)) and x > 0 for x in v):
                    raise ConfigError(f"generate.timing.{k} = {v!r}: must be 7 positive numbers (rad/s, rad/s^2)")
                tim[k] = tuple(float(x) for x in v)
        if "scale" in tim:
            check_range("generate.timing", "scale", tim["scale"], {"scale": (float, 0.0, 1.0, True)})
        return cls(n=d.get("n", cls.n), seed=d.get("seed", cls.seed), feasibility=FeasibilityConfig(**feas),
                   timing=TimingConfig(**tim))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
