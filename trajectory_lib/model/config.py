"""Model, loss and training-loop configuration (SPEC 6): commented, frozen dataclasses.

Defaults live in ``data_catalog.yaml`` (section ``train``, subsections ``model``, ``loss`` and
``loop``); :meth:`TrainSection.from_dict` builds all three and rejects unknown keys and
out-of-range values with one line naming field, value and allowed range (``ConfigError``).

Where the paper (Section 2.2, Fig. 3) leaves a choice open, the defaults below are ours:

- Encoder: 4 strided Conv1d layers (stride 2, kernel 4, padding 1) with 32, 64, 128, 256
  channels and ReLU, 512 -> 32 steps. Kernel 4 = 2 x stride: every output step of the
  mirrored transposed convolutions gets the same number of taps, so the decoder has no
  odd/even "checkerboard" pattern, which would show as joint jitter between consecutive steps
  (measured at latent 64: kernel 3 trains ~7 % faster, kernel 5 ~15 % slower).
- Label: "data and label concatenated" as ``n_tasks`` extra input channels, constant over
  time (the one-hot repeated at every step).
- Heads: linear dense layers for mu and log sigma^2 read the flattened conv features
  (256 x 32); ``hidden > 0`` inserts one dense + ReLU layer of that width before them.
- Decoder (mirrored): concat[z, y] -> dense (+ReLU) to (256 x 32) -> ConvTranspose1d stride 2
  with 128, 64, 32 channels and ReLU -> a last ConvTranspose1d to 7 channels, sigmoid (the data
  are normalised to [0, 1]).
- Optimiser: RMSprop at 1e-3 with Keras' defaults rho = 0.9, eps = 1e-7 (the paper's "Lambda
  layer" is Keras vocabulary); batch 64; early stopping with patience 8 on the validation loss.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

from trajectory_lib.core.config import ConfigError, check_range, reject_unknown

LATENT_SIZES = (16, 32, 64, 128)  # the paper's Models 16, 32, 64, 128
LossKind = Literal["paper", "task-space"]
LOSS_KINDS = ("paper", "task-space")
DEVICES = ("auto", "cpu", "cuda")
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class ModelConfig:
    latent: int = 64  # k, latent size: one of 16, 32, 64, 128
    channels: tuple[int, ...] = (32, 64, 128, 256)  # encoder Conv1d widths; the decoder mirrors them
    kernel: int = 4  # conv / transposed-conv kernel size (steps); a multiple of stride (no checkerboard)
    stride: int = 2  # every conv layer halves (encoder) or doubles (decoder) the length
    hidden: int = 0  # width of an extra dense + ReLU layer before the heads / after [z, y]; 0 = none
    n_joints: int = 7  # channels of x (Panda joints)
    n_steps: int = 512  # N_max; must be divisible by stride ** len(channels)
    n_tasks: int | None = None  # one-hot size; None = the dataset's task count (filled in by train())

    @property
    def bottleneck_steps(self) -> int:
        """Length after the encoder's strided convolutions (512 / 2^4 = 32 by default)."""
        return self.n_steps // self.stride ** len(self.channels)


@dataclass(frozen=True)
class LossConfig:
    # "paper": MAE (eq. 1) + KL (eq. 2); "task-space": that plus the mean pen-tip distance
    kind: LossKind = "paper"
    kl_weight: float = 1.0  # weight of the KL term (paper eq. 3: 1)
    # weight per metre of mean pen-tip distance (task-space kind only): 1000 makes a 1 cm mean
    # tip error cost 10, comparable with the summed MAE of a trained model (~0.003 x 3584)
    task_space_weight: float = 1000.0
    # reduction (losses.py): MAE summed over the 512 x 7 elements of a trajectory and KL summed over
    # the latent, both averaged over the batch (eq. 1's 1/N over data pairs); tip distance: mean, m


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 200  # at most; early stopping usually ends sooner
    batch_size: int = 64  # trajectories per mini-batch
    learning_rate: float = 1e-3  # RMSprop
    rmsprop_alpha: float = 0.9  # smoothing of the squared-gradient average (Keras rho)
    rmsprop_eps: float = 1e-7  # Keras' default
    patience: int = 8  # epochs without a better validation loss before stopping
    min_delta: float = 0.0  # an improvement must beat the best validation loss by more than this
    seed: int = 0  # model init, data order and reparameterisation noise are functions of it
    threads: int = 2  # torch.set_num_threads (the workers have 2 cores)
    train_split: Literal["train", "val", "test"] = "train"
    val_split: Literal["train", "val", "test"] = "val"  # early stopping watches this split
    device: Literal["auto", "cpu", "cuda"] = "auto"  # auto: CUDA when available
    # true: load the splits into memory; false: stream; auto: preload a split of at most 1 GiB
    preload: bool | Literal["auto"] = "auto"
    # streaming reads an uncompressed memory-mapped copy of each split (catalog: training_cache),
    # decoded once per dataset version, instead of decoding LZF shards on every batch (data.py)
    stream_copy: bool = True
    block_rows: int = 8  # contiguous shard rows read with one h5py slice (data.py)
    progress: bool = True  # rich progress bar on stderr


@dataclass(frozen=True)
class TrainSection:
    """The catalog's ``train`` section: model, loss and loop configuration."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    loop: TrainConfig = field(default_factory=TrainConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "TrainSection":
        data = data or {}
        reject_unknown(data, {"model", "loss", "loop"}, "train configuration sections")
        return cls(model=model_from_dict(data.get("model")), loss=loss_from_dict(data.get("loss")),
                   loop=train_from_dict(data.get("loop")))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def model_from_dict(data: dict[str, Any] | None) -> ModelConfig:
    cfg = _build(ModelConfig, data, "model")
    if cfg.latent not in LATENT_SIZES:
        raise ConfigError(f"train.model.latent = {cfg.latent!r}: must be one of {list(LATENT_SIZES)}")
    if not cfg.channels or not all(_is_int(c) and c >= 1 for c in cfg.channels):
        raise ConfigError(f"train.model.channels = {list(cfg.channels)}: must be a non-empty list of integers >= 1")
    if cfg.n_steps % cfg.stride ** len(cfg.channels):
        raise ConfigError(f"train.model.n_steps = {cfg.n_steps}: must be divisible by stride^layers "
                          f"= {cfg.stride}^{len(cfg.channels)}")
    return cfg


def loss_from_dict(data: dict[str, Any] | None) -> LossConfig:
    cfg = _build(LossConfig, data, "loss")
    if cfg.kind not in LOSS_KINDS:
        raise ConfigError(f"train.loss.kind = {cfg.kind!r}: must be one of {list(LOSS_KINDS)}")
    return cfg


def train_from_dict(data: dict[str, Any] | None) -> TrainConfig:
    cfg = _build(TrainConfig, data, "loop")
    for name in ("train_split", "val_split"):
        if getattr(cfg, name) not in SPLIT_NAMES:
            raise ConfigError(f"train.loop.{name} = {getattr(cfg, name)!r}: must be one of {list(SPLIT_NAMES)}")
    if cfg.device not in DEVICES:
        raise ConfigError(f"train.loop.device = {cfg.device!r}: must be one of {list(DEVICES)}")
    if not (isinstance(cfg.preload, bool) or cfg.preload == "auto"):
        raise ConfigError(f"train.loop.preload = {cfg.preload!r}: must be true, false or auto")
    for name in ("progress", "stream_copy"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"train.loop.{name} = {getattr(cfg, name)!r}: must be true or false")
    return cfg


# Allowed ranges: (kind, lower, upper, lower bound exclusive); None = unbounded.
_RANGES: dict[str, tuple[type, float | None, float | None, bool]] = {
    "model.kernel": (int, 1, None, False), "model.stride": (int, 1, None, False),
    "model.hidden": (int, 0, None, False), "model.n_joints": (int, 1, None, False),
    "model.n_steps": (int, 1, None, False), "model.n_tasks": (int, 1, None, False),
    "loss.kl_weight": (float, 0, None, False), "loss.task_space_weight": (float, 0, None, False),
    "loop.epochs": (int, 1, None, False), "loop.batch_size": (int, 1, None, False),
    "loop.learning_rate": (float, 0, None, True), "loop.rmsprop_alpha": (float, 0, 1, False),
    "loop.rmsprop_eps": (float, 0, None, True), "loop.patience": (int, 1, None, False),
    "loop.min_delta": (float, 0, None, False), "loop.seed": (int, 0, 2**63 - 1, False),
    "loop.threads": (int, 1, None, False), "loop.block_rows": (int, 1, None, False),
}


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check_range(key: str, value: Any) -> None:
    check_range("train", key, value, _RANGES, nullable=("model.n_tasks",))


def _build(cls: type, values: dict[str, Any] | None, section: str) -> Any:
    values = values or {}
    names = {f.name for f in fields(cls)}
    reject_unknown(values, names, f"keys in train.{section}", show_allowed=True)
    obj = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})
    for f in fields(obj):
        _check_range(f"{section}.{f.name}", getattr(obj, f.name))
    return obj
