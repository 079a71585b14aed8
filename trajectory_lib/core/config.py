"""Run configuration: a tree of commented, frozen dataclasses.

Defaults live in ``data_catalog.yaml`` (section ``run``); CLI options and flow parameters
override single fields. ``RunConfig.fingerprint()`` goes into every cache key, so a changed
setting re-runs exactly the stages that read it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

Format = Literal["simplified", "raw"]
DEFAULT_CATEGORIES = ("apple", "ant", "cactus", "candle", "crab", "duck", "face", "pig")


@dataclass(frozen=True)
class IngestConfig:
    format: Format = "simplified"
    categories: tuple[str, ...] = DEFAULT_CATEGORIES  # the tasks; label = index in this tuple
    per_class: int | None = 50_000  # cap per category, chosen by key_id hash; None = no cap
    max_line_bytes: int = 1_000_000  # longer ndjson lines are quarantined (line_too_long)
    rdp_epsilon: float = 2.0  # Ramer-Douglas-Peucker epsilon for raw drawings (simplified frame)
    # drawing-level augmentation (sketches/canvas.py, similarity_copies): each drawing also gives
    # this many copies under random similarity transforms on the canvas, key "<key_id>~a<j>",
    # each planned and validated like any drawing; the split follows the source drawing and the
    # evaluation commands originals only. 0 = none
    augment: int = 0
    augment_rotation_deg: float = 10.0  # rotation uniform in [-r, r] about the canvas centre
    augment_scale: tuple[float, float] = (0.75, 1.0)  # uniform scale of the fitted drawing
    # each canvas axis of a copy also scaled by a factor uniform in [1 - a, 1 + a] (an affine copy,
    # sketch-rnn's random scale factor); 0 = similarity copies only
    augment_stretch: float = 0.0


@dataclass(frozen=True)
class SplitConfig:
    train: float = 0.8
    val: float = 0.1
    test: float = 0.1


@dataclass(frozen=True)
class CanvasConfig:
    center_xyz: tuple[float, float, float] = (0.50, 0.0, 0.005)  # drawing surface centre, world, m
    yaw: float = 0.0  # canvas rotation about world z, rad
    size: float = 0.30  # square side, m
    thickness: float = 0.005  # board thickness; its bottom rests on the table (z = 0)
    margin: float = 0.02  # free border on every side, m


@dataclass(frozen=True)
class PenConfig:
    tip_offset: float = 0.20  # tip beyond the flange, m
    lift_height: float = 0.03  # pen-up height above the drawing surface, m
    max_spacing: float = 0.003  # pen-down waypoint spacing, m


@dataclass(frozen=True)
class SceneSection:
    # static boxes besides table and canvas: {"center": [x, y, z], "size": [sx, sy, sz], "yaw": rad}
    obstacles: tuple[dict[str, Any], ...] = ()
    pen_up_clearance: float = 0.005  # m, pen-up tip height above the canvas (validator)
    planner_padding: float = 0.01  # m, extra margin of the planner's sphere model


@dataclass(frozen=True)
class PlanningSection:
    planner: str = "RRTConnect"  # any ompl.geometric planner class name
    time_budget: float = 1.0  # s per OMPL query
    resolution: float = 0.02  # rad, collision-checking resolution along joint paths
    force_ompl: bool = False  # plan every transit with OMPL
    # resampling (planning/resample.py): a transit's share of the 512 steps weighs its joint-space
    # length (rad) times this against the strokes' length (m); the pen tip moves ~0.30 m per
    # joint radian in a transit, so 0.30 gives about one tip speed per step in the air and on
    # the paper; 0.05 (the first datasets) gave transits ~6x fewer steps per tip metre
    transit_metres_per_rad: float = 0.30
    # m above the surface: the pen's descent onto a stroke and rise off it get steps by length
    # like the strokes, between the lift height and this floor (> scene.pen_up_clearance, the
    # validator's bound); None: the whole lift in one step (docs/experiments.md, point 15)
    vertical_floor: float | None = None


@dataclass(frozen=True)
class ValidationSection:
    max_tip_error: float = 0.001  # m, pen-down tip to the commanded stroke (SPEC 4)
    max_joint_step: float = 0.25  # rad per joint between consecutive of the 512 steps
    # certified: every state and the motion between states certified collision-free (validator.py);
    # exhaustive: a pybullet query at each of the 512 states, nothing between (the reference)
    collision_check: str = "certified"


@dataclass(frozen=True)
class ExecutionSection:
    batch_size: int = 128  # drawings per planning task (seconds of work each; fewer tasks, less orchestration)
    # the last batches of a build are cut into pieces of this many drawings, spread over the local
    # pool's processes, so none idles at the end (not used on Dask)
    piece_size: int = 32
    # processes for the planning tasks (the workers have 2 cores); 0: plan in the flow's own
    # process, one batch at a time (a small build: no pool to start, ~8 CPU-s less)
    workers: int = 2
    dask_address: str | None = None  # e.g. tcp://scheduler:8786: run batch tasks on that Dask cluster


@dataclass(frozen=True)
class ShardSection:
    shard_size: int = 1024  # trajectories per HDF5 shard


# The sections that change a trajectory; the others say which drawings, where to run and how
# to shard. A batch artifact records only these, so an execution setting never changes its bytes.
TRAJECTORY_SECTIONS = ("canvas", "pen", "scene", "planning", "validation")


@dataclass(frozen=True)
class RunConfig:
    ingest: IngestConfig = field(default_factory=IngestConfig)
    split: SplitConfig = field(default_factory=SplitConfig)
    canvas: CanvasConfig = field(default_factory=CanvasConfig)
    pen: PenConfig = field(default_factory=PenConfig)
    scene: SceneSection = field(default_factory=SceneSection)
    planning: PlanningSection = field(default_factory=PlanningSection)
    validation: ValidationSection = field(default_factory=ValidationSection)
    execution: ExecutionSection = field(default_factory=ExecutionSection)
    shards: ShardSection = field(default_factory=ShardSection)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "RunConfig":
        """Build from a nested dict (the catalog's ``run`` section); unknown keys are errors."""
        data = data or {}
        reject_unknown(data, {f.name for f in fields(cls)}, "run configuration sections")
        parts = {}
        for f in fields(cls):
            sub_cls = type(getattr(cls(), f.name))
            parts[f.name] = _build(sub_cls, data.get(f.name, {}), f.name)
        return cls(**parts)

    def __post_init__(self) -> None:
        floor = self.planning.vertical_floor
        if floor is not None and not self.scene.pen_up_clearance < floor < self.pen.lift_height:
            raise ConfigError(f"run.planning.vertical_floor = {floor}: must lie between run.scene.pen_up_clearance "
                              f"({self.scene.pen_up_clearance}) and run.pen.lift_height ({self.pen.lift_height})")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def trajectory_dict(self) -> dict[str, Any]:
        """The :data:`TRAJECTORY_SECTIONS` of :meth:`to_dict`."""
        return {k: v for k, v in self.to_dict().items() if k in TRAJECTORY_SECTIONS}

    def with_overrides(self, **sections: dict[str, Any]) -> "RunConfig":
        """Return a copy with single fields replaced, e.g. ``ingest={"per_class": 10}``."""
        new = self
        for section, values in sections.items():
            values = {k: v for k, v in values.items() if v is not None}
            if values:
                current = getattr(new, section)
                new = replace(new, **{section: _build(type(current), {**asdict(current), **values}, section)})
        return new

    @classmethod
    def resolve(cls, defaults: dict[str, Any] | None, fmt: str | None = None, categories: list[str] | None = None,
                per_class: int | None = None, overrides: dict[str, dict[str, Any]] | None = None) -> "RunConfig":
        """The catalog's defaults with the CLI / flow parameters on top; raises ConfigError (one
        line naming field, value and allowed range) before anything starts."""
        cfg = cls.from_dict(defaults).with_overrides(ingest={
            "format": fmt, "categories": tuple(categories) if categories else None, "per_class": per_class})
        for section in overrides or {}:
            if section not in {f.name for f in fields(cls)}:
                raise ConfigError(f"unknown run configuration section {section!r}")
        return cfg.with_overrides(**(overrides or {}))

    def fingerprint(self, *sections: str) -> str:
        """sha256 of the named sections (all when none given), for cache keys and dataset versions."""
        d = self.to_dict()
        chosen = {k: d[k] for k in (sections or d.keys())}
        return hashlib.sha256(json.dumps(chosen, sort_keys=True).encode()).hexdigest()[:16]


class ConfigError(ValueError):
    """A configuration value out of its allowed range: one line naming field, value and range."""


# Allowed ranges of the numeric fields: (kind, lower, upper, lower bound exclusive).
_RANGES: dict[str, tuple[type, float | None, float | None, bool]] = {
    "ingest.per_class": (int, 1, None, False), "ingest.max_line_bytes": (int, 1, None, False),
    "ingest.rdp_epsilon": (float, 0, None, False), "ingest.augment": (int, 0, 64, False),
    "ingest.augment_rotation_deg": (float, 0, 180, False),
    "ingest.augment_stretch": (float, 0, 0.5, False),
    "split.train": (float, 0, 1, False), "split.val": (float, 0, 1, False), "split.test": (float, 0, 1, False),
    "canvas.yaw": (float, None, None, False), "canvas.size": (float, 0, None, True),
    "canvas.thickness": (float, 0, None, True), "canvas.margin": (float, 0, None, False),
    "pen.tip_offset": (float, 0.06, None, True), "pen.lift_height": (float, 0, None, True),
    "pen.max_spacing": (float, 0, None, True),
    "scene.pen_up_clearance": (float, 0, None, False), "scene.planner_padding": (float, 0, None, False),
    "planning.time_budget": (float, 0, None, True), "planning.resolution": (float, 0, None, True),
    "planning.transit_metres_per_rad": (float, 0, None, True), "planning.vertical_floor": (float, 0, None, True),
    "validation.max_tip_error": (float, 0, None, True), "validation.max_joint_step": (float, 0, None, True),
    "execution.batch_size": (int, 1, None, False), "execution.workers": (int, 0, None, False),
    "execution.piece_size": (int, 1, None, False),
    "shards.shard_size": (int, 1, None, False),
}


def reject_unknown(given: Any, allowed: set[str], what: str, show_allowed: bool = False) -> None:
    """ConfigError ``unknown {what}: [...]`` naming the keys of ``given`` not in ``allowed``."""
    unknown = set(given) - allowed
    if unknown:
        raise ConfigError(f"unknown {what}: {sorted(unknown)}" + (f" (allowed: {sorted(allowed)})" if show_allowed else ""))


Range = tuple[type, "float | None", "float | None", bool]  # (kind, lower, upper, lower bound exclusive)


def check_range(section: str, key: str, value: Any, ranges: dict[str, Range], nullable: tuple[str, ...] = (),
                note: str = "") -> None:
    """ConfigError ``{section}.{key} = value: must be <range>`` when ``value`` is not in ``ranges[key]``
    (of the right type, not bool, not NaN); keys not in ``ranges``, or None for a ``nullable``
    key, pass."""
    if key not in ranges or (value is None and key in nullable):
        return
    kind, lo, hi, open_lo = ranges[key]
    ok = (isinstance(value, int) if kind is int else isinstance(value, (int, float))) and not isinstance(value, bool)
    ok = ok and value == value  # NaN
    ok = ok and (lo is None or (value > lo if open_lo else value >= lo)) and (hi is None or value <= hi)
    if not ok:
        what = "an integer" if kind is int else "a number"
        allowed = (f"{what} in [{lo}, {hi}]" if lo is not None and hi is not None else
                   f"{what} {'>' if open_lo else '>='} {lo}" if lo is not None else what)
        raise ConfigError(f"{section}.{key} = {value!r}: must be {allowed}{note}")


def _check_range(section: str, name: str, value: Any) -> None:
    key = f"{section}.{name}"
    check_range("run", key, value, _RANGES, nullable=("ingest.per_class", "planning.vertical_floor"),
                note={"ingest.per_class": " (or null for no cap)",
                      "planning.vertical_floor": " (or null for a one-step lift)"}.get(key, ""))


def _build(cls: type, values: dict[str, Any], section: str) -> Any:
    names = {f.name: f for f in fields(cls)}
    reject_unknown(values, set(names), f"keys in run.{section}")
    coerced = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    obj = cls(**coerced)
    _check(obj, section)
    return obj


def _check(obj: Any, section: str) -> None:
    for f in fields(obj):
        _check_range(section, f.name, getattr(obj, f.name))
    if section == "ingest":
        lo_hi = obj.augment_scale
        if not (len(lo_hi) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in lo_hi)
                and 0 < lo_hi[0] <= lo_hi[1] <= 1):
            raise ConfigError(f"run.ingest.augment_scale = {list(lo_hi)}: must be [low, high] with 0 < low <= high <= 1")
    if isinstance(obj, IngestConfig):
        if obj.format not in ("simplified", "raw"):
            raise ConfigError(f"run.ingest.format = {obj.format!r}: must be 'simplified' or 'raw'")
        if not obj.categories:
            raise ConfigError("run.ingest.categories = []: must name at least one category")
        if len(set(obj.categories)) != len(obj.categories):
            raise ConfigError(f"run.ingest.categories = {list(obj.categories)}: must not repeat a category")
    if isinstance(obj, ValidationSection) and obj.collision_check not in ("certified", "exhaustive"):
        raise ConfigError(f"run.validation.collision_check = {obj.collision_check!r}: must be 'certified' or 'exhaustive'")
    if isinstance(obj, SplitConfig):
        total = obj.train + obj.val + obj.test
        if abs(total - 1) > 1e-9:
            raise ConfigError(f"run.split = {obj.train}/{obj.val}/{obj.test}: the fractions must sum to 1 (not {total:g})")
    if isinstance(obj, CanvasConfig):
        if obj.size <= 2 * obj.margin:
            raise ConfigError(f"run.canvas.margin = {obj.margin}: must be less than half of run.canvas.size ({obj.size})")
        if len(obj.center_xyz) != 3:
            raise ConfigError(f"run.canvas.center_xyz = {list(obj.center_xyz)}: needs 3 numbers")
    if isinstance(obj, SceneSection):
        for o in obj.obstacles:
            if set(o) - {"center", "size", "yaw"} or len(o.get("center", ())) != 3 or len(o.get("size", ())) != 3:
                raise ConfigError(f"run.scene.obstacles: {o}: each needs center [x, y, z] and size [sx, sy, sz]")
