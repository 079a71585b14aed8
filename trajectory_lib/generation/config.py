"""Generation settings: the ``generate`` section of ``data_catalog.yaml`` (SPEC 8)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from trajectory_lib.core.config import ConfigError, check_range, reject_unknown
from trajectory_lib.export.animation import AnimationConfig
from trajectory_lib.export.timing import TimingConfig
from trajectory_lib.generation.repair import RepairConfig
from trajectory_lib.simulation.feasibility import FeasibilityConfig


PRIORS = ("parzen", "model", "diffusion")  # generate.prior; parzen and diffusion: model/latent_prior.py KINDS


@dataclass(frozen=True)
class GenerateConfig:
    n: int = 16  # drawings per run
    seed: int = 0
    # where --prior draws z: "parzen" (a Parzen window on the train codes: draws its task,
    # docs/experiments.md point 18), "model" (the recipe's own p(z | y): the learned diagonal
    # Gaussian of fit, N(0, I) of the paper's) or "diffusion" (model/latent_prior.py)
    prior: str = "parzen"
    # the parzen prior's bandwidth over each task's code spacing; None: model/latent_prior.py
    # PARZEN_SCALE, chosen on val for fit (docs/experiments.md points 21 and 25)
    parzen_scale: float | None = None
    feasibility: FeasibilityConfig = FeasibilityConfig()
    timing: TimingConfig = TimingConfig()
    repair: RepairConfig = RepairConfig()  # `repair: false` or a mapping of RepairConfig's fields
    animation: AnimationConfig = AnimationConfig()  # `animation: false` or a mapping of its fields

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "GenerateConfig":
        d = dict(d or {})
        reject_unknown(d, {"n", "seed", "prior", "parzen_scale", "feasibility", "timing", "repair", "animation"},
                       "generate keys", show_allowed=True)
        if d.get("prior", cls.prior) not in PRIORS:
            raise ConfigError(f"generate.prior = {d['prior']!r}: must be one of {list(PRIORS)}")
        if d.get("parzen_scale") is not None:
            check_range("generate", "parzen_scale", d["parzen_scale"], {"parzen_scale": (float, 0.0, None, True)})
        for k in ("n", "seed"):
            if k in d:
                check_range("generate", k, d[k], {"n": (int, 1, None, False), "seed": (int, 0, None, False)})
        feas = dict(d.get("feasibility") or {})
        reject_unknown(feas, {f.name for f in fields(FeasibilityConfig)}, "generate.feasibility keys", show_allowed=True)
        for k, v in feas.items():
            check_range("generate.feasibility", k, v, {f.name: (float, 0.0, None, f.name != "min_pen_down_fraction")
                                                       for f in fields(FeasibilityConfig)})
        repair = _repair_config(d.get("repair", True))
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
        return cls(n=d.get("n", cls.n), seed=d.get("seed", cls.seed), prior=d.get("prior", cls.prior),
                   parzen_scale=None if d.get("parzen_scale") is None else float(d["parzen_scale"]), feasibility=FeasibilityConfig(**feas),
                   timing=TimingConfig(**tim), repair=repair, animation=_animation_config(d.get("animation", True)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


_ANIMATION_RANGES = {"per_task": (int, 0, None, False), "frames": (int, 2, None, False),
                     "width": (int, 16, 4096, False), "height": (int, 16, 4096, False),
                     "speed": (float, 0.0, None, True), "hold_s": (float, 0.0, None, False),
                     "camera_distance": (float, 0.0, None, True), "camera_yaw": (float, None, None, False),
                     "camera_pitch": (float, -90.0, 90.0, False)}


def _animation_config(value: Any) -> AnimationConfig:
    """``generate.animation``: true / false, or a mapping of AnimationConfig's fields (on unless it says)."""
    if isinstance(value, bool):
        return AnimationConfig(enabled=value)
    if not isinstance(value, dict):
        raise ConfigError(f"generate.animation = {value!r}: must be true, false or a mapping of settings")
    reject_unknown(value, {f.name for f in fields(AnimationConfig)}, "generate.animation keys", show_allowed=True)
    if not isinstance(value.get("enabled", True), bool):
        raise ConfigError(f"generate.animation.enabled = {value['enabled']!r}: must be true or false")
    for k, v in value.items():
        check_range("generate.animation", k, v, _ANIMATION_RANGES)
    return AnimationConfig(**value)


def _repair_config(value: Any) -> RepairConfig:
    """``generate.repair``: true / false, or a mapping of RepairConfig's fields (on unless it says)."""
    if isinstance(value, bool):
        return RepairConfig(enabled=value)
    if not isinstance(value, dict):
        raise ConfigError(f"generate.repair = {value!r}: must be true, false or a mapping of settings")
    allowed = {f.name: f for f in fields(RepairConfig)}
    reject_unknown(value, set(allowed), "generate.repair keys", show_allowed=True)
    for k, v in value.items():
        if k == "enabled":
            if not isinstance(v, bool):
                raise ConfigError(f"generate.repair.enabled = {v!r}: must be true or false")
        elif k in ("min_run", "ik_iterations"):
            check_range("generate.repair", k, v, {k: (int, 1 if k == "min_run" else 0, None, False)})
        else:
            check_range("generate.repair", k, v, {k: (float, 0.0, None, True)})
    cfg = RepairConfig(**value)
    if cfg.pen_down_below > cfg.pen_up_above:
        raise ConfigError(f"generate.repair: pen_down_below {cfg.pen_down_below} must not exceed pen_up_above "
                          f"{cfg.pen_up_above} (the hysteresis band)")
    return cfg
