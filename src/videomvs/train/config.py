"""Training configuration: dataclasses with one docstring per field (parsed by tyro, saved as JSON in the run folder).

:class:`PairTrainConfig` and :class:`FusionTrainConfig` share :class:`TrainConfigBase`; the data pipeline is
:class:`DataConfig`; architecture values come from a named preset (``videomvs.models.presets``) plus the optional
per-field overrides of :class:`ArchOverrides`. The defaults are the paper's supplementary (and the official
``dvmvs/config.py`` / ``run-training.py``) values. :func:`config_to_dict` / :func:`config_from_dict` convert a
config to and from plain JSON values.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import tyro

from videomvs.config_utils import NETWORK_SIZE_MULTIPLE, parse_size
from videomvs.errors import ConfigError
from videomvs.models.networks import ArchConfig
from videomvs.models.presets import PRESETS, TRAIN_SIZES, arch_from_preset
from videomvs.synthetic.world_registry import WORLDS


def _make_arch_overrides() -> type:
    """A dataclass with one optional field per :class:`ArchConfig` field (None = take the preset's value)."""
    hints = typing.get_type_hints(ArchConfig)
    specs = []
    for f in fields(ArchConfig):
        help_text = f"override the preset's {f.name} (ArchConfig default: {f.default!r})"
        specs.append((f.name, Annotated[Optional[hints[f.name]], tyro.conf.arg(help=help_text)], None))
    cls = dataclasses.make_dataclass("ArchOverrides", specs)
    cls.__module__ = __name__
    cls.__doc__ = "Per-field overrides of the preset's architecture (unset = the preset's value)."
    return cls


ArchOverrides = _make_arch_overrides()
"""Dataclass with every :class:`~videomvs.models.ArchConfig` field as ``Optional`` (default None)."""


#: ``--data.world``: a synthetic world (:data:`videomvs.synthetic.world_registry.WORLDS`) or ``mix`` (rooms and
#: procedural scenes interleaved by ``--data.rooms-fraction``, :func:`videomvs.train.data.scene_world`).
DataWorld = Literal[(*WORLDS, "mix")]  # type: ignore[valid-type]


@dataclass
class DataConfig:
    """Where training samples come from and how they are chosen, preprocessed and augmented."""

    train_split: Optional[Path] = None
    """Split file listing training scene folders (one per line, '#' comments; relative paths resolve against
    --data.root, else the split file's folder). Scenes are in the project's layout with depth/."""
    val_split: Optional[Path] = None
    """Split file listing validation scene folders (same format)."""
    root: Optional[Path] = None
    """Folder that relative entries of the split files resolve against."""
    synthetic_train: int = 0
    """Number of synthetic training scenes generated on the fly, in memory (seeds synthetic_seed + i)."""
    synthetic_val: int = 0
    """Number of synthetic validation scenes (seeds synthetic_seed + 1000000 + i)."""
    synthetic_seed: int = 0
    """First seed of the synthetic scenes."""
    world: DataWorld = "procedural"
    """Synthetic world: procedural (analytic shapes, procedural textures), rooms (furniture models and photo
    textures from Debian packages, docs/synthetic.md) or mix (both, interleaved by --data.rooms-fraction)."""
    rooms_fraction: float = 0.5
    """With --data.world mix: fraction of the synthetic scenes (training and validation) from the rooms world."""
    synthetic_frames: int = 200
    """Frames per synthetic scene."""
    synthetic_size: str = "320x256"
    """Render size WIDTHxHEIGHT of synthetic scenes (then cropped and resized like real images)."""
    synthetic_fps: float = 30.0
    """Frame rate of synthetic trajectories (lower = more motion per frame, so fewer frames give samples)."""
    synthetic_objects: Optional[int] = None
    """Objects per synthetic room (None: the generator's choice)."""
    synthetic_texture_size: int = 256
    """Texture side of synthetic surfaces (power of two)."""
    synthetic_options: tuple[Literal["clutter", "photo_surfaces", "glossy", "lighting", "handheld", "wide_fov",
                                     "sensor", "rolling_shutter"], ...] = ()
    """World options of the synthetic scenes (videomvs.synthetic.SyntheticConfig, docs/synthetic.md "World
    options"; rooms-only ones are skipped in procedural scenes of --data.world mix). Default: none."""
    cache_frames: int = 2048
    """Rendered synthetic frames kept in memory per process (each data worker), over all scenes together (least
    recently used are dropped; about 0.57 MB a frame at 320x256). With --data.frame-cache the frames are on disk
    anyway, and a small value (or 0) saves memory."""
    frame_cache: Optional[str] = None
    """Folder of rendered synthetic frames on disk, shared by runs, resumes and data workers: a frame is rendered
    once, written there and read back afterwards (same bytes, so training is unchanged). Keyed by each scene's
    configuration and the renderer's source, so stale frames are never read (videomvs.train.frame_cache)."""
    live_scenes: int = 0
    """Synthetic scene objects (meshes, textures: about 0.1 GB for a rooms scene) kept alive per process; the
    least recently used are rebuilt when needed again (0: keep all). Frames are unchanged; with a frame cache that
    holds the frames, a small value bounds the memory of runs over hundreds of scenes."""
    image_size: Optional[str] = None
    """Network input WIDTHxHEIGHT (multiples of 32); default the preset's training size (paper: 256x256)."""
    crop: bool = True
    """Centre-crop to the aspect ratio of image_size before resizing (the supplementary's 640x480 -> 480x480 ->
    256x256)."""
    min_pose_distance: float = 0.125
    """Smallest pose distance between the two frames of a pair / consecutive frames of a subsequence."""
    max_pose_distance: float = 0.325
    """Largest such pose distance (thresholds are multiplied by each crawl pass's factor)."""
    pair_min_translation: float = 0.05
    """Smallest translation (m) between the frames of a pair (official value)."""
    subsequence_translation_ratio: float = 0.5
    """Subsequences need a translation of at least this times the (multiplied) minimum pose distance (official)."""
    crawl_step: int = 3
    """Stride between the start frames of subsequences in each crawl pass (official train_crawl_step)."""
    subsequence_length: int = 8
    """Frames per fusion training subsequence (pair training always uses 2)."""
    color_jitter: bool = True
    """Random gamma, contrast and brightness (same for a whole sample, official ranges) during training."""
    random_reverse: bool = True
    """Reverse the frame order of half of the training samples."""
    scale_augmentation: bool = True
    """Random geometric scale of depths and pose translations, narrowed to keep the ground truth inside the planes."""
    scale_range: tuple[float, float] = (0.666, 1.5)
    """Interval of the geometric scale factor (the supplementary's default)."""
    scale_range_narrow: Optional[tuple[float, float]] = (0.8, 1.25)
    """Interval used for half of the samples instead (the official pipeline's second interval; None: never)."""
    workers: int = 2
    """DataLoader worker processes per training process (0: load in the main process)."""
    val_samples: int = 64
    """Validation samples (an evenly spaced subset of the crawled validation samples)."""
    max_scenes: Optional[int] = None
    """Use only the first N scenes of each split (quick experiments)."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` for inconsistent values."""
        if self.synthetic_train < 0 or self.synthetic_val < 0:
            raise ConfigError("--data.synthetic-train and --data.synthetic-val must be >= 0")
        if self.train_split is None and self.synthetic_train == 0:
            raise ConfigError("no training data: pass --data.train-split FILE and/or --data.synthetic-train N")
        if not 0 < self.min_pose_distance < self.max_pose_distance:
            raise ConfigError(
                f"need 0 < --data.min-pose-distance < --data.max-pose-distance, got "
                f"{self.min_pose_distance} and {self.max_pose_distance}"
            )
        if self.crawl_step < 1:
            raise ConfigError(f"--data.crawl-step must be >= 1, got {self.crawl_step}")
        if self.subsequence_length < 2:
            raise ConfigError(f"--data.subsequence-length must be >= 2, got {self.subsequence_length}")
        for name in ("scale_range", "scale_range_narrow"):
            value = getattr(self, name)
            if value is not None and not 0 < value[0] <= value[1]:
                raise ConfigError(f"--data.{name.replace('_', '-')} must be 0 < LOW <= HIGH, got {value}")
        if self.workers < 0 or self.val_samples < 0 or self.cache_frames < 0 or self.live_scenes < 0:
            raise ConfigError("--data.workers, --data.val-samples, --data.cache-frames and --data.live-scenes must "
                              "be >= 0")
        if not self.synthetic_fps > 0:
            raise ConfigError(f"--data.synthetic-fps must be positive, got {self.synthetic_fps}")
        if self.synthetic_frames < 2:
            raise ConfigError(f"--data.synthetic-frames must be >= 2, got {self.synthetic_frames}")
        if not 0.0 <= self.rooms_fraction <= 1.0:
            raise ConfigError(f"--data.rooms-fraction must be in [0, 1], got {self.rooms_fraction}")
        parse_size(self.synthetic_size, "--data.synthetic-size", multiple=1)
        if self.image_size is not None:
            parse_size(self.image_size, "--data.image-size", multiple=NETWORK_SIZE_MULTIPLE)


@dataclass
class TrainConfigBase:
    """Options shared by pair and fusion training."""

    out: Path
    """Run folder: config.json, checkpoints/, tb/ (TensorBoard), metrics.jsonl."""
    resume: bool = False
    """Continue the run in --out from its newest checkpoint, bit for bit, with its saved configuration (only
    --steps-like limits, intervals, --stop-after, workers, progress and threads may be changed)."""
    preset: Literal["paper", "small"] = "paper"
    """Architecture preset (videomvs.models.presets): paper = the paper's networks, small = CPU-trainable."""
    arch: ArchOverrides = field(default_factory=ArchOverrides)  # type: ignore[valid-type]
    """Per-field architecture overrides on top of the preset."""
    data: DataConfig = field(default_factory=DataConfig)
    """Data sources, sample selection, preprocessing and augmentation."""
    seed: int = 0
    """Seed of the initialisation, the data order and every augmentation."""
    batch_size: int = 4
    """Samples per step and process (under torchrun the global batch is this times the number of processes)."""
    lr: float = 1e-4
    """Adam learning rate (the peak of --lr-schedule)."""
    lr_schedule: Literal["constant", "cosine"] = "constant"
    """Learning rate within each stage: constant (the paper), or cosine = a linear warm-up over --warmup-steps,
    then a half-cosine decay to --lr-min-factor times the stage's rate at the stage's last step (for runs with a
    fixed budget; the rate is a function of the step, so resumes stay bit-exact as long as --steps is kept)."""
    warmup_steps: int = 0
    """Linear warm-up steps at the start of each stage (cosine schedule only)."""
    lr_min_factor: float = 0.05
    """Final learning rate of a cosine stage, as a fraction of its rate."""
    betas: tuple[float, float] = (0.9, 0.999)
    """Adam betas."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    cost_loss_weight: float = 0.0
    """Weight of the cost-volume matching loss added for every cost volume (videomvs.train.loss.
    cost_volume_matching_loss: cross-entropy of the plane scores against the ground-truth plane). A training aid
    when MnasNet starts from random weights, where the depth losses alone leave the cost volume unused for a long
    time; 0 = the paper's loss."""
    bn_recalibration_batches: int = 0
    """Re-estimate every BatchNorm's running statistics over N fixed training batches (no gradient) before each
    validation, at the end of each stage and at the start of each stage that freezes modules (they run in eval
    mode). MnasNet's momentum of 0.0003 suits ImageNet weights; from random weights its statistics lag far behind
    (videomvs.train.batchnorm). 0 = never (the official behaviour)."""
    grad_clip: Optional[float] = None
    """Clip the gradient norm to this value (None: no clipping, as the paper)."""
    freeze_bn: bool = False
    """Keep every BatchNorm in eval mode with frozen affine parameters (official train_freeze_batch_normalization)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to train (auto: CUDA when available). Under torchrun each process takes the GPU of its LOCAL_RANK."""
    amp: Literal["auto", "off", "bf16", "fp16"] = "auto"
    """Mixed precision for the convolutions (geometry and loss stay float32): auto = bf16 on CUDA (fp16 + loss
    scaling where bf16 is unsupported); on the CPU bf16 with a channels-last model when the CPU has AMX/AVX512-BF16
    (several times faster there), else off. ``off`` trains in float32."""
    deterministic: bool = False
    """torch.use_deterministic_algorithms(True) (CPU training is deterministic anyway; needed for bit-exact GPU
    resumes)."""
    log_every: int = 10
    """Write scalars to TensorBoard and metrics.jsonl every N steps."""
    preview_every: int = 500
    """Write preview images (input, ground truth, prediction) to TensorBoard every N steps (0: never)."""
    val_every: int = 1000
    """Validate every N steps and at the end of each stage (0: only at stage ends; needs validation data)."""
    ckpt_every: int = 1000
    """Write a checkpoint every N steps (and always at the end of a stage and when stopping)."""
    keep_checkpoints: int = 3
    """Numbered checkpoints to keep (older ones are deleted; best_*.pt are kept)."""
    stop_after: Optional[int] = None
    """Stop after this many steps in this invocation, with a checkpoint (continue later with --resume)."""
    overfit_batches: int = 0
    """Debug: train on the first N batches over and over, without augmentation (0: off)."""
    verify_replicas: bool = True
    """Under torchrun: compare a checksum of every process's parameters at the end (replicas.json); error if any
    differs."""
    tensorboard: bool = True
    """Write TensorBoard scalars and previews to RUN/tb (needs the tensorboard package)."""
    threads: Optional[int] = None
    """CPU threads for torch in each process (default: torch's choice; torchrun sets 1)."""
    progress: bool = True
    """Show a progress bar."""

    network = "pair"  # class attribute, not a field

    def validate(self) -> None:
        """Raise :class:`ConfigError` for inconsistent values."""
        self.data.validate()
        if self.batch_size < 1:
            raise ConfigError(f"--batch-size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise ConfigError(f"--lr must be positive, got {self.lr}")
        if self.bn_recalibration_batches < 0:
            raise ConfigError("--bn-recalibration-batches must be >= 0")
        if self.cost_loss_weight < 0:
            raise ConfigError(f"--cost-loss-weight must be >= 0, got {self.cost_loss_weight}")
        if self.warmup_steps < 0:
            raise ConfigError("--warmup-steps must be >= 0")
        if not 0.0 <= self.lr_min_factor <= 1.0:
            raise ConfigError(f"--lr-min-factor must be in [0, 1], got {self.lr_min_factor}")
        for name in ("log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1")
        for name in ("preview_every", "val_every", "overfit_batches"):
            if getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0")
        if self.keep_checkpoints < 1:
            raise ConfigError("--keep-checkpoints must be >= 1")
        if self.stop_after is not None and self.stop_after < 1:
            raise ConfigError("--stop-after must be >= 1")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError("--grad-clip must be positive")
        self.arch_config()  # raises for bad overrides

    def arch_config(self) -> ArchConfig:
        """The resolved architecture: the preset with the overrides applied."""
        try:
            return arch_from_preset(self.preset, config_to_dict(self.arch))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad architecture options: {exc}") from None

    def image_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        if self.data.image_size is None:
            return TRAIN_SIZES[self.preset]
        return parse_size(self.data.image_size, "--data.image-size", multiple=NETWORK_SIZE_MULTIPLE)


@dataclass
class PairTrainConfig(TrainConfigBase):
    """Train the pair network (supplementary: Adam 1e-4, batch 14, 600K steps, MnasNet frozen for 200K)."""

    batch_size: int = 14
    """Samples (pairs) per step and process."""
    steps: int = 600_000
    """Total training steps."""
    freeze_backbone_steps: int = 200_000
    """Keep the MnasNet layers frozen for the first N steps (stage 'backbone_frozen'; then stage 'all')."""
    backbone_weights: Optional[Path] = None
    """Initial MnasNet weights: a torchvision mnasnet1_0 state dict (.pth, ImageNet) or a videomvs .safetensors
    file (the paper starts from PyTorch's ImageNet weights)."""
    init_from: Optional[Path] = None
    """Initial weights of the whole pair network: a pair run folder (its newest checkpoint), a checkpoint .pt or a
    .safetensors file (continues an earlier run with a new configuration; the optimiser starts fresh). Applied
    before --backbone-weights."""
    two_way: bool = True
    """Predict both images of a pair as the reference in turn."""
    flip_augmentation: bool = True
    """Randomly flip the cost volume, features, image and depth horizontally (supplementary)."""

    network = "pair"

    def validate(self) -> None:
        super().validate()
        if self.steps < 1:
            raise ConfigError(f"--steps must be >= 1, got {self.steps}")
        if self.freeze_backbone_steps < 0:
            raise ConfigError("--freeze-backbone-steps must be >= 0")


FUSION_STAGES: tuple[str, ...] = ("cell_decoder", "fpn_encoder", "everything", "cell_finetune")
"""The supplementary's fusion training stages, in order."""


@dataclass
class FusionTrainConfig(TrainConfigBase):
    """Train the fusion network in the supplementary's stages (batch 4, subsequences of 8)."""

    batch_size: int = 4
    """Subsequences per step and process."""
    init_from: Optional[Path] = None
    """Initial weights: a pair run folder (its newest checkpoint), a checkpoint .pt, or a .safetensors file. From a
    pair network the feature extractor, FPN and encoder are taken; from a fusion network everything."""
    init_decoder: bool = False
    """Also take the decoder from a pair network (the paper initialises it randomly)."""
    stages: tuple[Literal["cell_decoder", "fpn_encoder", "everything", "cell_finetune"], ...] = FUSION_STAGES
    """Stages to run, in order: cell_decoder (cell + decoder, rest frozen), fpn_encoder (+ FPN + encoder),
    everything (all), all warping the hidden state with ground-truth depth; cell_finetune (only the cell, warping
    with the network's own detached predictions, lr --finetune-lr)."""
    cell_decoder_steps: int = 25_000
    """Steps of stage cell_decoder."""
    fpn_encoder_steps: int = 25_000
    """Steps of stage fpn_encoder."""
    everything_steps: int = 950_000
    """Steps of stage everything (the paper trains up to 1000K steps in total, with early stopping)."""
    cell_finetune_steps: int = 25_000
    """Steps of stage cell_finetune."""
    finetune_lr: float = 5e-5
    """Learning rate of stage cell_finetune."""
    finetune_from_best: bool = True
    """Start cell_finetune from the best validated checkpoint of stage everything (when there is one)."""

    network = "fusion"

    def validate(self) -> None:
        super().validate()
        if not self.stages:
            raise ConfigError("--stages must name at least one stage")
        order = [FUSION_STAGES.index(s) for s in self.stages]
        if order != sorted(set(order)):
            raise ConfigError(f"--stages must be distinct and in the order {' '.join(FUSION_STAGES)}")
        for s in self.stages:
            if getattr(self, f"{s}_steps") < 1:
                raise ConfigError(f"--{s.replace('_', '-')}-steps must be >= 1")
        if not self.finetune_lr > 0:
            raise ConfigError("--finetune-lr must be positive")


TrainConfig = Union[
    Annotated[PairTrainConfig, tyro.conf.subcommand("pair")],
    Annotated[FusionTrainConfig, tyro.conf.subcommand("fusion")],
]
"""``videomvs train pair|fusion``: the union tyro turns into two sub-commands."""

RESUME_MUTABLE: frozenset[str] = frozenset(
    {
        "resume", "steps", "cell_decoder_steps", "fpn_encoder_steps", "everything_steps", "cell_finetune_steps",
        "log_every", "preview_every", "val_every", "ckpt_every", "keep_checkpoints", "stop_after", "verify_replicas",
        "threads", "progress", "tensorboard", "data.workers", "data.val_samples",
        "data.frame_cache", "data.cache_frames", "data.live_scenes",
    }
)
"""Options that ``--resume`` may change (limits, intervals, resources); any other difference is an error.
Changing a stage's steps is allowed only for stages that have not started."""


# ---------------------------------------------------------------------------------------------------------------
# sizes and JSON conversion


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A (nested) dataclass as plain JSON values (paths as strings, tuples as lists)."""

    def conv(value: Any) -> Any:
        if is_dataclass(value) and not isinstance(value, type):
            return {f.name: conv(getattr(value, f.name)) for f in fields(value)}
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, (tuple, list)):
            return [conv(v) for v in value]
        return value

    return conv(cfg)


def _convert(tp: Any, value: Any, where: str) -> Any:
    if value is None:
        return None
    origin = typing.get_origin(tp)
    if origin is Annotated:
        return _convert(typing.get_args(tp)[0], value, where)
    if origin in (Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _convert(args[0], value, where)
        return value
    if is_dataclass(tp):
        return config_from_dict(tp, value, where)
    if tp is Path:
        return Path(value)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, where) for v in value)
        return tuple(_convert(a, v, where) for a, v in zip(args, value))
    if tp is float and isinstance(value, int):
        return float(value)
    return value


def config_from_dict(cls: type, data: dict[str, Any], where: str = "config") -> Any:
    """Rebuild dataclass ``cls`` from :func:`config_to_dict` output; unknown keys raise :class:`ConfigError`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object for {cls.__name__}")
    hints = typing.get_type_hints(cls, include_extras=True)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown option(s) {unknown} for {cls.__name__}")
    kwargs = {name: _convert(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def config_differences(a: Any, b: Any) -> list[tuple[str, Any, Any]]:
    """``(dotted name, value in a, value in b)`` for every differing field of two configs of the same class."""
    da, db = config_to_dict(a), config_to_dict(b)
    out: list[tuple[str, Any, Any]] = []

    def walk(x: Any, y: Any, prefix: str) -> None:
        if isinstance(x, dict) and isinstance(y, dict):
            for key in sorted(set(x) | set(y)):
                walk(x.get(key), y.get(key), f"{prefix}{key}" if not prefix else f"{prefix}.{key}")
        elif x != y:
            out.append((prefix, x, y))

    walk(da, db, "")
    return out


__all__ = [
    "ArchOverrides", "DataConfig", "FUSION_STAGES", "FusionTrainConfig", "PRESETS", "PairTrainConfig",
    "RESUME_MUTABLE", "TrainConfig", "TrainConfigBase", "config_differences", "config_from_dict", "config_to_dict",
    "parse_size",
]
