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
NORMALIZATIONS = ("limits", "dataset")
RESIDUALS = ("none", "task_mean", "pca")
OUTPUTS = ("sigmoid", "linear")
PRIORS = ("standard", "learned")
OPTIMIZERS = ("rmsprop", "adamw")
LR_SCHEDULES = ("constant", "warmup_cosine")
MONITORS = ("val_loss", "val_tip_max")
PRECISIONS = ("float32", "bfloat16", "auto")
SPLIT_NAMES = ("train", "val", "test")


@dataclass(frozen=True)
class ModelConfig:
    latent: int = 64  # k, latent size: one of 16, 32, 64, 128
    channels: tuple[int, ...] = (32, 64, 128, 256)  # encoder Conv1d widths; the decoder mirrors them
    # the encoder's own widths, one per layer of channels (empty = channels): a wider encoder with
    # the same decoder, the amortization gap's first candidate (Cremer et al. 2018, sec. 5.2)
    encoder_channels: tuple[int, ...] = ()
    kernel: int = 4  # conv / transposed-conv kernel size (steps); a multiple of stride (no checkerboard)
    stride: int = 2  # every conv layer halves (encoder) or doubles (decoder) the length
    hidden: int = 0  # width of an extra dense + ReLU layer before the heads / after [z, y]; 0 = none
    # residual blocks (two kernel-3 convs) after every strided / transposed conv; > 0 also keeps
    # channels[0] up to 512 steps and maps them to the joints with a 1-step conv (cvae.py)
    blocks: int = 0
    n_joints: int = 7  # channels of x (Panda joints)
    n_steps: int = 512  # N_max; must be divisible by stride ** len(channels)
    n_tasks: int | None = None  # one-hot size; None = the dataset's task count (filled in by train())
    # what the network sees and fits (cvae.py, "Fit space"). limits: the shards' [0, 1] by the
    # paper's joint limits (SPEC 3.5); dataset: each joint standardised by the train split's
    # mean / std, stored in the weights and undone at decode
    normalization: Literal["limits", "dataset"] = "limits"
    # task_mean: the network codes the residual from the train split's mean trajectory of the
    # task (stored in the weights); pca: what the pca baseline of the same size misses, starting
    # as that baseline (cvae.py); none: the whole trajectory (paper)
    residual: Literal["none", "task_mean", "pca"] = "none"
    output: Literal["sigmoid", "linear"] = "sigmoid"  # the decoder's last activation (sigmoid: paper)
    # p(z | y): standard N(0, I) (paper); learned: N(m_y, diag s_y^2) per task, learnt with the
    # KL term (a conditional prior, Sohn et al. 2015), so sampling from the prior meets the codes
    prior: Literal["standard", "learned"] = "standard"
    # the encoder also reads the pen-tip path (FK of its input, 3 channels standardised by the
    # train split's task means): the drawing in the space its shape and its copies' similarity
    # transforms are simple in, which the joints reach only through the Panda's kinematics
    encoder_tip: bool = False
    # dropout after every strided encoder convolution while training (0 = none): a regulariser for an
    # encoder that fits its train drawings better than it generalises (docs/experiments.md point 20)
    encoder_dropout: float = 0.0
    # the encoder reads its joint channels low-passed by a fixed Gaussian of this standard
    # deviation in steps (0 = as they are; cut at 3 sigma, the ends padded by repetition): an
    # anti-aliasing filter before the strided convolutions (Zhang 2019, "Making convolutional
    # networks shift-invariant again"), so that step-to-step input noise, which a path of
    # 512 steps does not have, is averaged before it reaches them (issue 33). Only the convolutions'
    # joint channels: the pca residual's linear code and the encoder_tip channels read x unfiltered
    encoder_smoothing: float = 0.0
    # the encoder also reads, per joint, a robust estimate of its input's noise (the MAD of the
    # second differences over time, Donoho & Johnstone 1994), as channels constant over time like
    # the label: one network that knows whether a command is clean or noisy, so the denoising
    # criterion (loop.input_noise) need not cost the clean commands their accuracy (issue 33)
    encoder_noise_level: bool = False
    # the encoder's joint channels clipped to [-c, c] in fit space (0 = not clipped): clean
    # commands lie within 4.2 of the train mean in each joint's std (dataset normalisation), while
    # the paper's Gaussian noise is 1-27 of them, so a clip at 5 leaves clean commands as they are
    # and bounds what noise can push through the ReLUs (issue 33)
    encoder_clip: float = 0.0
    # a second encoder, of the same shape, reads the commands whose estimated noise (the
    # encoder_noise_level estimate, its largest joint, the shards' units) lies above this level; 0 =
    # one encoder. The denoising criterion's strong noise then trains that encoder and not the one
    # that reads clean commands (issue 33)
    denoising_encoder_above: float = 0.0
    # the encoder's joint channels read the command projected onto the leading principal subspace
    # of this many components of the train split's residuals from the task means (the shards'
    # units; 0 = as it is): white input noise keeps only m / 3584 of its energy, while a clean
    # command, which lies near that subspace, keeps nearly all of its (a PCA denoiser; issue 33)
    encoder_subspace: int = 0
    # the decoder also reads the encoder_noise_level estimate of the command it redraws (the same
    # channels, one value per joint, appended to [z, y]; clean: the floor, as when generating from
    # a prior): a noisy command's code may then be drawn as the blur its noise leaves, and a
    # clean one sharply, by one network (a noise-conditional decoder; issue 33)
    decoder_noise_level: bool = False
    # the decoder also writes the pen state: a head on the features of its last layer, detached
    # and clipped apart (the joints are fitted as without it), a pen-down logit per step, trained by
    # loss.pen_state_weight; generation's repair draws with it instead of reading the pen from
    # the decoded tip's height (a pen bit like sketch-rnn's, Ha & Eck 2017)
    pen_head: bool = False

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
    # KL weight ramps linearly from 0 to kl_weight over this many optimiser steps (0 = from step 0)
    kl_warmup_steps: int = 0
    # free bits (Kingma et al. 2016, eq. 15): each latent unit's batch-mean KL below this many nats
    # costs nothing, so the optimiser cannot win by switching units off (0 = the plain KL)
    free_bits: float = 0.0
    # weight per metre of the smooth max over the path of the pen-tip error (losses.py), aimed at
    # Table 2's max-over-path accuracy; 0 = off. Temperature in metres (smaller: closer to the max)
    tip_weight: float = 0.0
    tip_temperature: float = 0.005
    # > 0: the temperature starts here and falls geometrically to tip_temperature over the step
    # budget (training.tip_temperature_at): the soft max learns fast, the sharp one aims at the max
    tip_temperature_start: float = 0.0
    # weight per metre of the mean pen-tip distance over the target's pen-down steps (the strokes
    # a drawing is recognised by; losses.py); 0 = off. A step is pen-down when the target tip lies
    # within stroke_height of the trajectory's lowest tip (a horizontal canvas: the surface)
    stroke_weight: float = 0.0
    stroke_height: float = 0.005
    # weight per metre of the pen-state hinge (losses.py): a pen-down step of the target whose tip
    # rises above pen_down_below, or a pen-up one (pen_up_from above the surface) whose tip sinks
    # below pen_up_above, costs the excess; 0 = off. Between generation's repair thresholds (12/18 mm)
    pen_weight: float = 0.0
    pen_down_below: float = 0.004
    pen_up_from: float = 0.025
    pen_up_above: float = 0.024
    # weight of the pen head's binary cross-entropy (model.pen_head), summed over the steps and
    # averaged over the batch; the target's pen is down within stroke_height of its lowest tip
    pen_state_weight: float = 0.0
    # reduction (losses.py): MAE summed over the 512 x 7 elements of a trajectory and KL summed over
    # the latent, both averaged over the batch (eq. 1's 1/N over data pairs); tip distance: mean, m


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 200  # at most; early stopping usually ends sooner
    batch_size: int = 64  # trajectories per mini-batch
    optimizer: Literal["rmsprop", "adamw"] = "rmsprop"
    learning_rate: float = 1e-3  # peak learning rate
    rmsprop_alpha: float = 0.9  # smoothing of the squared-gradient average (Keras rho)
    rmsprop_eps: float = 1e-7  # Keras' default
    weight_decay: float = 0.0  # AdamW's decoupled weight decay
    # constant, or a linear warm-up over warmup_steps then a cosine to 0 at the step budget
    lr_schedule: Literal["constant", "warmup_cosine"] = "constant"
    warmup_steps: int = 0
    # optimiser steps at most (0 = epochs alone); the last epoch stops at the budget. The
    # schedules are functions of the step, so a resumed run is bit-equal (CPU)
    max_steps: int = 0
    grad_clip: float = 0.0  # max global gradient norm (0 = no clipping)
    # > 0: keep an exponential moving average of the weights (Polyak averaging), decay
    # min(ema_decay, (1 + step) / (10 + step)) per step; validation, early stopping and the
    # exported weights use the average (training.py)
    ema_decay: float = 0.0
    # early stopping watches val_loss (paper) or val_tip_max: the mean over the val split of the
    # max-over-path pen-tip error decoded from z = mu, the quantity Table 2's AP punishes
    monitor: Literal["val_loss", "val_tip_max"] = "val_loss"
    patience: int = 8  # epochs without a better monitored value before stopping
    patience_steps: int = 0  # > 0: patience in optimiser steps instead of epochs
    min_delta: float = 0.0  # an improvement must beat the best validation loss by more than this
    seed: int = 0  # model init, data order and reparameterisation noise are functions of it
    threads: int = 2  # torch.set_num_threads (the workers have 2 cores); $TRAJECTORY_TORCH_THREADS overrides it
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
    # the denoising criterion (Im et al. 2017): this fraction of the training trajectories reach
    # the encoder with noise added, the decoder's target staying the clean path; half Gaussian,
    # half uniform, at a level log-uniform in [input_noise_min, input_noise_max] (a Gaussian's
    # variance, a uniform's peak; the evaluation's noise, in the shards' units; training.py).
    # 0 = off (the paper)
    input_noise: float = 0.0
    input_noise_min: float = 1e-4
    input_noise_max: float = 0.01
    # the noisy inputs' loss trains the encoder (and the prior) only: the decoder learns from the
    # clean inputs' codes alone, so that it is not taught to hedge for the codes a noisy command
    # gets; the encoder learns to send a noisy command where the decoder draws it clean (issue 33)
    input_noise_encoder_only: bool = False
    input_noise_gaussian: float = 0.5  # the share of the noisy trajectories that get Gaussian noise (the rest uniform)
    # the network's forward pass in training: float32, or bfloat16 autocast (convolutions and dense
    # layers in bfloat16; the code heads, the output layer, weights, loss, gradients and optimiser
    # state at full precision; 1.3-1.5x the steps per second on an AVX-512 BF16 CPU:
    # benchmarks/train_step_options.py), or auto: bfloat16 where the hardware has it natively, else
    # float32 (training.resolve_precision). Validation and evaluation always run in float32
    precision: Literal["float32", "bfloat16", "auto"] = "float32"
    fused_optimizer: bool = False  # AdamW's fused kernel (one pass over the weights; ~5 % per step on CPU)


# Recipes: named overrides of the model / loss / loop sections (catalog ``train.recipes``). A
# recipe names a model family (registry.model_name); these are always defined, the catalog may
# add more or override them.
BUILTIN_RECIPES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},  # the sections as written: the paper's recipe (SPEC 6)
    "task-space": {"loss": {"kind": "task-space"}},  # the paper's, plus the mean pen-tip term
}


def recipes(data: dict[str, Any] | None) -> dict[str, dict[str, dict[str, Any]]]:
    """Every recipe of a ``train`` section: the built-in ones updated by ``recipes``."""
    return {**BUILTIN_RECIPES, **((data or {}).get("recipes") or {})}


def default_recipe(data: dict[str, Any] | None) -> str:
    return (data or {}).get("recipe") or "paper"


def check_train_section(data: dict[str, Any] | None) -> None:
    """Every recipe of a catalog ``train`` section builds a valid configuration (ConfigError,
    one line, naming the recipe, otherwise): run where the catalog is loaded, before any work."""
    known = recipes(data)
    if default_recipe(data) not in known:
        raise ConfigError(f"train.recipe = {default_recipe(data)!r}: must be one of {sorted(known)} "
                          "(catalog train.recipes)")
    for name in known:
        try:
            for latent in LATENT_SIZES:
                TrainSection.from_dict(data, recipe=name, latent=latent)
        except ConfigError as exc:
            raise ConfigError(f"train recipe {name!r}: {exc}") from None


@dataclass(frozen=True)
class TrainSection:
    """The catalog's ``train`` section: model, loss and loop configuration of one recipe."""

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    loop: TrainConfig = field(default_factory=TrainConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None, recipe: str | None = None,
                  latent: int | None = None) -> "TrainSection":
        """The sections with ``recipe``'s overrides (default: the section's ``recipe``), for
        ``latent`` (default: the model section's) with the recipe's ``by_latent`` overrides of
        that size on top: ``by_latent: {128: {model: {residual: pca}}}``."""
        data = data or {}
        reject_unknown(data, {"model", "loss", "loop", "recipe", "recipes"}, "train configuration sections")
        known = recipes(data)
        name = recipe or default_recipe(data)
        if name not in known:
            raise ConfigError(f"train recipe {name!r}: must be one of {sorted(known)} (catalog train.recipes)")
        over = known[name] or {}
        reject_unknown(over, {"model", "loss", "loop", "by_latent"}, f"sections of train recipe {name!r}")
        by_latent = over.get("by_latent") or {}
        for size, sections in by_latent.items():
            if int(size) not in LATENT_SIZES:
                raise ConfigError(f"train recipe {name!r}: by_latent key {size!r} must be one of {list(LATENT_SIZES)}")
            reject_unknown(sections or {}, {"model", "loss", "loop"}, f"sections of train recipe {name!r} by_latent {size}")
        merged = {k: {**(data.get(k) or {}), **(over.get(k) or {})} for k in ("model", "loss", "loop")}
        if latent is not None:
            merged["model"]["latent"] = latent
        size_over = {int(k): v or {} for k, v in by_latent.items()}.get(int(merged["model"].get("latent", 64)), {})
        merged = {k: {**merged[k], **(size_over.get(k) or {})} for k in merged}
        section = cls(model=model_from_dict(merged["model"]), loss=loss_from_dict(merged["loss"]),
                      loop=train_from_dict(merged["loop"]))
        check_pen_head(section.model, section.loss)
        return section

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_pen_head(model: ModelConfig, loss: LossConfig) -> None:
    """ConfigError unless a pen head and its loss come together: an untrained head would hand
    generation's repair a random pen state, and the loss term alone would train nothing."""
    if model.pen_head != (loss.pen_state_weight > 0):
        raise ConfigError(f"train.model.pen_head = {str(model.pen_head).lower()} with train.loss.pen_state_weight = "
                          f"{loss.pen_state_weight}: a pen head needs a weight > 0, and the weight needs the head")


def model_from_dict(data: dict[str, Any] | None) -> ModelConfig:
    cfg = _build(ModelConfig, data, "model")
    if cfg.latent not in LATENT_SIZES:
        raise ConfigError(f"train.model.latent = {cfg.latent!r}: must be one of {list(LATENT_SIZES)}")
    if not cfg.channels or not all(_is_int(c) and c >= 1 for c in cfg.channels):
        raise ConfigError(f"train.model.channels = {list(cfg.channels)}: must be a non-empty list of integers >= 1")
    if cfg.encoder_channels and (len(cfg.encoder_channels) != len(cfg.channels)
                                 or not all(_is_int(c) and c >= 1 for c in cfg.encoder_channels)):
        raise ConfigError(f"train.model.encoder_channels = {list(cfg.encoder_channels)}: must be empty or "
                          f"{len(cfg.channels)} integers >= 1, one per layer of channels")
    if cfg.n_steps % cfg.stride ** len(cfg.channels):
        raise ConfigError(f"train.model.n_steps = {cfg.n_steps}: must be divisible by stride^layers "
                          f"= {cfg.stride}^{len(cfg.channels)}")
    # the decoder's ConvTranspose1d must multiply the length by exactly the stride (cvae.py):
    # output_padding = stride - kernel + 2 (kernel - 1) // 2 must lie in [0, stride)
    if not (_is_int(cfg.kernel) and _is_int(cfg.stride) and cfg.kernel >= 1 and cfg.stride >= 1
            and 0 <= cfg.stride - cfg.kernel + 2 * ((cfg.kernel - 1) // 2) < cfg.stride):
        raise ConfigError(f"train.model.kernel = {cfg.kernel!r} with stride {cfg.stride!r}: the decoder cannot "
                          "undo the stride exactly; use an odd kernel (the paper's: kernel 5, stride 2)")
    _one_of("model", cfg, normalization=NORMALIZATIONS, residual=RESIDUALS, output=OUTPUTS, prior=PRIORS)
    if _is_int(cfg.encoder_subspace) and _is_int(cfg.n_steps) and _is_int(cfg.n_joints) \
            and cfg.encoder_subspace >= cfg.n_steps * cfg.n_joints:
        raise ConfigError(f"train.model.encoder_subspace = {cfg.encoder_subspace!r}: must be below the command's "
                          f"{cfg.n_steps * cfg.n_joints} values (n_steps x n_joints)")
    for name in ("encoder_tip", "pen_head", "encoder_noise_level", "decoder_noise_level"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"train.model.{name} = {getattr(cfg, name)!r}: must be true or false")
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
    _one_of("loop", cfg, optimizer=OPTIMIZERS, lr_schedule=LR_SCHEDULES, monitor=MONITORS, precision=PRECISIONS)
    if cfg.ema_decay >= 1:  # the range check admits 1.0: an average that never leaves the initial weights
        raise ConfigError(f"train.loop.ema_decay = {cfg.ema_decay!r}: must be a number in [0, 1) "
                          "(0 turns the moving average off)")
    if cfg.fused_optimizer is True and cfg.optimizer != "adamw":
        raise ConfigError(f"train.loop.fused_optimizer = true: only with optimizer adamw, not {cfg.optimizer!r}")
    if cfg.input_noise_min > cfg.input_noise_max:
        raise ConfigError(f"train.loop.input_noise_min = {cfg.input_noise_min!r} exceeds input_noise_max = "
                          f"{cfg.input_noise_max!r}")
    if not (isinstance(cfg.preload, bool) or cfg.preload == "auto"):
        raise ConfigError(f"train.loop.preload = {cfg.preload!r}: must be true, false or auto")
    for name in ("progress", "stream_copy", "input_noise_encoder_only", "fused_optimizer"):
        if not isinstance(getattr(cfg, name), bool):
            raise ConfigError(f"train.loop.{name} = {getattr(cfg, name)!r}: must be true or false")
    return cfg


# Allowed ranges: (kind, lower, upper, lower bound exclusive); None = unbounded.
_RANGES: dict[str, tuple[type, float | None, float | None, bool]] = {
    "model.kernel": (int, 1, None, False), "model.stride": (int, 1, None, False),
    "model.hidden": (int, 0, None, False), "model.encoder_dropout": (float, 0.0, 0.9, False),
    "model.encoder_smoothing": (float, 0.0, 32.0, False), "model.encoder_clip": (float, 0.0, None, False), "model.denoising_encoder_above": (float, 0.0, None, False), "model.encoder_subspace": (int, 0, None, False), "model.blocks": (int, 0, None, False), "model.n_joints": (int, 1, None, False),
    "model.n_steps": (int, 1, None, False), "model.n_tasks": (int, 1, None, False),
    "loss.kl_weight": (float, 0, None, False), "loss.task_space_weight": (float, 0, None, False),
    "loss.kl_warmup_steps": (int, 0, None, False), "loss.free_bits": (float, 0, None, False),
    "loss.tip_weight": (float, 0, None, False), "loss.tip_temperature": (float, 0, None, True), "loss.tip_temperature_start": (float, 0, None, False),
    "loss.stroke_weight": (float, 0, None, False), "loss.stroke_height": (float, 0, None, True),
    "loss.pen_weight": (float, 0, None, False), "loss.pen_state_weight": (float, 0, None, False), "loss.pen_down_below": (float, 0, None, False),
    "loss.pen_up_from": (float, 0, None, True), "loss.pen_up_above": (float, 0, None, True),
    "loop.weight_decay": (float, 0, None, False), "loop.warmup_steps": (int, 0, None, False),
    "loop.max_steps": (int, 0, None, False), "loop.grad_clip": (float, 0, None, False),
    "loop.patience_steps": (int, 0, None, False), "loop.ema_decay": (float, 0, 1, False),
    "loop.epochs": (int, 1, None, False), "loop.batch_size": (int, 1, None, False),
    "loop.learning_rate": (float, 0, None, True), "loop.rmsprop_alpha": (float, 0, 1, False),
    "loop.rmsprop_eps": (float, 0, None, True), "loop.patience": (int, 1, None, False),
    "loop.min_delta": (float, 0, None, False), "loop.seed": (int, 0, 2**63 - 1, False),
    "loop.threads": (int, 1, None, False), "loop.block_rows": (int, 1, None, False),
    "loop.input_noise": (float, 0, 1, False), "loop.input_noise_gaussian": (float, 0, 1, False), "loop.input_noise_min": (float, 0, None, True),
    "loop.input_noise_max": (float, 0, None, True),
}


def _one_of(section: str, cfg: Any, **allowed: tuple[str, ...]) -> None:
    for name, values in allowed.items():
        if getattr(cfg, name) not in values:
            raise ConfigError(f"train.{section}.{name} = {getattr(cfg, name)!r}: must be one of {list(values)}")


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
