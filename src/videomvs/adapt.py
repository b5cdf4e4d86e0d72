"""Self-supervised adaptation of trained weights to one scene: images, poses and intrinsics only, no ground truth.

Two modes share one engine (the network's training forward :meth:`videomvs.models.PairNet.step` and the losses of
:mod:`videomvs.train.selfsup`):

* **offline** (:func:`adapt_model`, ``videomvs adapt``): the scene's keyframes and their measurement frames are
  chosen exactly as the online predictor chooses them (:func:`videomvs.keyframes.simulate_keyframes`, the official
  buffer); each Adam step takes one window of ``subsequence`` consecutive keyframes (the fusion network runs them in
  order, carrying its recurrent state, its hidden state warped with its own detached predictions as at inference;
  the pair network predicts each keyframe alone) and minimises the photometric reprojection of every keyframe's
  measurement frames into it, plus edge-aware smoothness (and optionally multi-view consistency);
* **online** (:class:`OnlineAdapter`, ``videomvs predict --adapt online``): a wrapper around
  :meth:`videomvs.online.OnlineDepthPredictor.step`. Each keyframe is predicted first with the current weights;
  the weights are pulled part of the way back to the base weights (``anchor``); the keyframe is scored with the
  base weights too, and when they do better the adapted weights are dropped (``base_check``); otherwise one Adam
  step (learning rate warmed up over the first updates) is taken on the self-supervised loss of that keyframe (its
  measurement frames from the predictor's buffer, the warm recurrent state its prediction started from). With
  ``decoder-cell`` the keyframe is then decoded again with the updated weights, so its returned depth already
  benefits from its own update, and so do the next keyframes. A loss-spike guard restores the last weights that
  gave a healthy loss when a keyframe's loss is non-finite or jumps above ``spike_factor`` × the median of the
  recent ones.

Which parameters learn: ``all``; ``decoder-cell`` (the decoder and the recurrent cell, as the fusion training's
first stage — features, FPN and encoder stay, so their cached outputs stay valid); ``norm`` (BatchNorm statistics
re-estimated on the scene's frames, then only the BatchNorm scales and shifts learn). BatchNorms normalise with
their running statistics throughout (the model stays in eval mode): batches of one window would make batch
statistics noisy.

Ground truth is never read: :func:`load_scene_without_depth` never opens ``depth/``, and nothing here calls
:meth:`videomvs.data.scene.Scene.depth`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np
import torch
from torch import nn

from videomvs import geometry
from videomvs.errors import ConfigError, SceneError
from videomvs.io_utils import sha256_file
from videomvs.keyframes import KeyframeEvent, simulate_keyframes
from videomvs.log import logger
from videomvs.train.selfsup import (
    SelfSupWeights, denormalize_image, depth_consistency, selfsup_loss,
)

ParamSet = Literal["all", "decoder-cell", "norm"]
PARAM_SETS: tuple[str, ...] = ("all", "decoder-cell", "norm")
AmpMode = Literal["auto", "off", "bf16"]


# ----------------------------------------------------------------------------------------------------------
# the scene, without its ground truth

def load_scene_without_depth(path: str | os.PathLike, *, max_frames: int | None = None):
    """Load and validate a scene folder as :func:`videomvs.data.scene.load_scene` does, never opening ``depth/``.

    The scene is read through a temporary view of the folder that holds only ``images/``, ``poses.txt`` and
    ``K.txt`` (symbolic links), so whether the scene has ground truth makes no difference.

    Args:
        path: the scene folder.
        max_frames: keep only the first N frames.
    Returns:
        The :class:`~videomvs.data.scene.Scene` (``has_depth`` False, paths under ``path``).
    Raises:
        SceneError: as ``load_scene`` (the message names the files under ``path``).
    """
    from videomvs.data.scene import load_scene

    root = Path(path)
    if not root.is_dir():
        load_scene(root)  # raises the usual message for a missing folder or a file
    with tempfile.TemporaryDirectory(prefix=".videomvs-adapt-") as tmp:
        view = Path(tmp) / root.name
        view.mkdir()
        for name in ("images", "poses.txt", "K.txt"):
            if (root / name).exists():
                (view / name).symlink_to((root / name).resolve())
        try:
            scene = load_scene(view, check_files=False, max_frames=max_frames, progress=False)
        except SceneError as exc:
            raise SceneError(str(exc).replace(str(view), str(root))) from None
    return dataclasses.replace(scene, root=root, image_paths=[root / "images" / n for n in scene.names],
                               depth_paths=None)


# ----------------------------------------------------------------------------------------------------------
# training samples, as the online buffer picks them

@dataclass(frozen=True)
class PlannedKeyframe:
    """A keyframe of the online run: its frame index and its measurement frames (cost-volume order)."""

    index: int
    measurement_indices: tuple[int, ...]


def keyframe_plan(world_T_cam: np.ndarray, n_measurement: int) -> list[list[PlannedKeyframe]]:
    """The keyframes the online predictor would predict, split where tracking is lost.

    Args:
        world_T_cam: (N, 4, 4) camera-to-world poses (NaN rows = tracking lost).
        n_measurement: measurement frames per keyframe.
    Returns:
        Segments of consecutive keyframes (each non-empty), in stream order.
    """
    segments: list[list[PlannedKeyframe]] = [[]]
    for step in simulate_keyframes(world_T_cam, n_measurement):
        if step.event is KeyframeEvent.TRACKING_LOST:
            segments.append([])
        elif step.event is KeyframeEvent.KEYFRAME:
            segments[-1].append(PlannedKeyframe(step.index, tuple(step.measurement_indices)))
    return [s for s in segments if s]


def make_windows(segments: Sequence[Sequence[PlannedKeyframe]], length: int) -> list[list[PlannedKeyframe]]:
    """Every run of ``length`` consecutive keyframes inside a segment (a shorter segment is one window)."""
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    windows = []
    for seg in segments:
        if len(seg) <= length:
            windows.append(list(seg))
        else:
            windows.extend(list(seg[i:i + length]) for i in range(len(seg) - length + 1))
    return windows


@dataclass
class SceneFrames:
    """The preprocessed frames adaptation needs, as the predictor preprocesses them.

    Attributes:
        images_n3hw: (N, 3, h, w) float32 normalised network input images.
        world_T_cam_n44: (N, 4, 4) poses rounded to float32 (as the networks see them).
        K_b33: (1, 3, 3) float32 network-resolution intrinsics.
        rows: frame index → row.
    """

    images_n3hw: torch.Tensor
    world_T_cam_n44: torch.Tensor
    K_b33: torch.Tensor
    rows: dict[int, int]


def load_frames(scene, indices: Sequence[int], network_size: tuple[int, int], *, crop: bool = False) -> SceneFrames:
    """Read and preprocess the frames ``indices`` of ``scene``: images only, by the predictor's
    :class:`videomvs.data.preprocess.Preprocessor`.

    Args:
        scene: a :class:`~videomvs.data.scene.Scene`.
        indices: frame indices (finite poses).
        network_size: (width, height) network input.
        crop: centre-crop as ``predict --crop``.
    """
    from videomvs.data.preprocess import Preprocessor, image_to_tensor

    pre = Preprocessor(scene.K, scene.image_size, network_size, crop=crop)
    order = sorted(set(int(i) for i in indices))
    images = torch.cat([image_to_tensor(pre.image(scene.image(i))) for i in order])
    poses = torch.from_numpy(np.stack([scene.world_T_cam[i] for i in order]).astype(np.float32))
    return SceneFrames(images, poses, torch.from_numpy(pre.K_33.astype(np.float32))[None],
                       {i: r for r, i in enumerate(order)})


# ----------------------------------------------------------------------------------------------------------
# which parameters learn

def select_parameters(model: nn.Module, params: str) -> list[nn.Parameter]:
    """Set ``requires_grad`` for the parameter set ``params`` and return the trainable parameters.

    Args:
        model: a :class:`~videomvs.models.PairNet` / :class:`~videomvs.models.FusionNet`.
        params: ``all``; ``decoder-cell`` (decoder + recurrent cell; the pair network has no cell); ``norm``
            (BatchNorm scales and shifts).
    """
    from videomvs.train.stages import group_of

    if params not in PARAM_SETS:
        raise ConfigError(f"params must be one of {', '.join(PARAM_SETS)}, got {params!r}")
    norm_ids = {id(p) for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)
                for p in m.parameters(recurse=False)}
    trainable = []
    for name, p in model.named_parameters():
        if params == "all":
            on = True
        elif params == "decoder-cell":
            on = group_of(name) in ("decoder", "cell")
        else:
            on = id(p) in norm_ids
        p.requires_grad_(on)
        if on:
            trainable.append(p)
    return trainable


def _adam(params: list[nn.Parameter], lr: float) -> torch.optim.Optimizer:
    """Adam, with the fused implementation (one kernel over all parameters, 3× faster on the CPU) where available."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr)


def _amp_line(amp: str, amp_dtype: torch.dtype | None, device: torch.device) -> str:
    """How the steps' precision was chosen, for the log (:func:`videomvs.cpu.amp_text`, as ``train`` says it)."""
    from videomvs import cpu

    return cpu.amp_text(amp, "bf16" if amp_dtype == torch.bfloat16 else "off", device.type)


def amp_dtype_for(amp: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for ``amp``: ``bf16``; ``auto`` = bf16 on CUDA and on CPUs with native bf16, else off."""
    if amp == "off":
        return None
    if amp == "bf16":
        return torch.bfloat16
    if amp != "auto":
        raise ConfigError(f"amp must be auto, off or bf16, got {amp!r}")
    if device.type == "cuda":
        return torch.bfloat16
    from videomvs import cpu

    return torch.bfloat16 if cpu.bf16_supported() else None


# ----------------------------------------------------------------------------------------------------------
# the loss of one window

def window_loss(
    objective, frames: SceneFrames, window: Sequence[PlannedKeyframe], weights: SelfSupWeights,
    depths: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Self-supervised loss of a window of consecutive keyframes, averaged over its keyframes.

    Args:
        objective: a :func:`videomvs.train.objectives.make_objective` module of the model (its batched features and
            precision contexts are used; its supervised loss is not).
        frames: the preprocessed frames (every keyframe of the window and its measurement frames).
        window: the keyframes, in stream order (the fusion network carries its state through them).
        weights: loss weights.
        depths: when given, each keyframe's predicted full-resolution depth (1, 1, h, w), detached, is appended.
    Returns:
        ``(loss, terms)``: scalar float32 loss (differentiable) and the mean ``photometric``, ``smoothness``,
        ``consistency`` and ``mask_fraction`` as floats.
    """
    from videomvs.models import FusionNet, FusionState

    model = objective.model
    device = next(model.parameters()).device
    needed = sorted({k.index for k in window} | {m for k in window for m in k.measurement_indices})
    rows = torch.tensor([frames.rows[i] for i in needed])
    images = frames.images_n3hw[rows].to(device)[None]  # 1,U,3,h,w
    poses = frames.world_T_cam_n44[rows].to(device)
    K = frames.K_b33.to(device)
    at = {idx: j for j, idx in enumerate(needed)}
    feats = objective.batched_features(images)
    rgb = denormalize_image(images[0])
    hooks = objective.hooks(images)
    state = None
    previous: tuple[torch.Tensor, torch.Tensor] | None = None  # (depth, pose) of the previous keyframe
    total = images.new_zeros((), dtype=torch.float32)
    sums = {"photometric": 0.0, "smoothness": 0.0, "consistency": 0.0, "mask_fraction": 0.0}
    for kf in window:
        i, ms = at[kf.index], [at[m] for m in kf.measurement_indices]
        pose = poses[i:i + 1]
        out = model.step(feats[i], [feats[j][0] for j in ms], pose, [poses[j:j + 1] for j in ms], K,
                         images[:, i], state, hooks=hooks)
        with objective.full_precision(images):
            inverse = [inv.float() for inv in out.depth.inverse_depths]
            src_T_refs = [geometry.relative_pose(poses[j:j + 1], pose) for j in ms]
            loss, terms = selfsup_loss(rgb[i:i + 1], [rgb[j:j + 1] for j in ms], inverse, src_T_refs, K, weights)
            depth = 1.0 / inverse[-1]
            if weights.consistency > 0 and previous is not None:
                consistency = depth_consistency(depth, previous[0], geometry.relative_pose(previous[1], pose), K)
                loss = loss + weights.consistency * consistency
                sums["consistency"] += float(consistency.detach())
        total = total + loss
        for key in ("photometric", "smoothness", "mask_fraction"):
            sums[key] += float(terms[key])
        previous = (depth, pose)
        if depths is not None:
            depths.append(out.depth.depth_full.detach().float())
        if isinstance(model, FusionNet):
            assert out.state is not None
            state = FusionState(hidden=out.state.hidden, cell=out.state.cell,
                                depth_b1hw=out.depth.depth_full.detach().float(), world_T_cam=pose)
    n = max(len(window), 1)
    return total / n, {k: v / n for k, v in sums.items()}


# ----------------------------------------------------------------------------------------------------------
# offline adaptation

@dataclass
class AdaptSettings:
    """What offline adaptation does (recorded in the adapted weights' provenance)."""

    steps: int = 480
    """Adam steps at most (one window each); ``steps_per_window`` and the time budget may give fewer."""
    steps_per_window: float = 16.0
    """Steps per training window (0 = always ``steps``): the schedule scales with the scene. HoloLens' 283
    windows reach the 480 cap; a 25-keyframe scene gets what its shorter budget (``short_budget``) allows."""
    lr: float = 5e-5
    """Adam learning rate (constant after a short linear warm-up)."""
    warmup_steps: int = 10
    """Steps of linear learning-rate warm-up."""
    params: ParamSet = "all"
    """Which parameters learn (:func:`select_parameters`)."""
    subsequence: int = 4
    """Consecutive keyframes per window."""
    measurement_frames: int = 2
    """Measurement frames per keyframe (as ``predict --measurement-frames``)."""
    loss: SelfSupWeights = field(default_factory=SelfSupWeights)
    """Loss weights."""
    amp: AmpMode = "auto"
    """Autocast of the convolutions: ``bf16`` (the fast CPU path of ``train --amp bf16``), ``off``, or ``auto``."""
    grad_clip: float = 1.0
    """Gradient-norm clipping."""
    eval_windows: int = 8
    """Evenly spaced training windows on which the loss is measured before and after."""
    seed: int = 0
    """Seed of the window order."""
    time_budget: float | None = 290.0
    """Wall-clock budget of the whole run in seconds (frames loaded, losses measured, guard checks, steps): the
    steps stop when the next one and the final measurements would not fit, so that the run takes about this long
    on any CPU (290 s, so that the command with its start-up stays within 5 minutes: on HoloLens all 480 steps fit
    on a 2-core AMX Xeon, about 390 on a 2-core AVX2-only EPYC; docs/adaptation.md). None = no budget."""
    short_keyframes: int = 25
    """Scenes with at most this many keyframes are short: their budget is ``short_budget``."""
    short_budget: float | None = 45.0
    """Time budget of a short scene in seconds (so that ``adapt`` on it costs under a minute with its start-up);
    None = ``time_budget``."""
    min_keyframes: int = 10
    """The floor: a scene with fewer keyframes is not adapted (the base weights are returned, with the reason)."""
    min_train_windows: int = 3
    """The floor: fewer training windows (after the held-out blocks) are not adapted either."""
    guard: bool = True
    """Hold out keyframes and keep the best weights seen on them, the base weights included (:mod:`videomvs.adapt_guard`)."""
    guard_holdout_every: int = 8
    """One held-out block per this many keyframes (at least ``guard_min_blocks``)."""
    guard_block: int = 2
    """Consecutive keyframes per held-out block (2: one pair for the consistency signal)."""
    guard_min_blocks: int = 2
    """Held-out blocks at least; a scene too short for them is refused."""
    guard_max_blocks: int = 8
    """Held-out blocks at most (a long scene keeps 16 held-out keyframes: checks stay cheap, training keeps the
    rest)."""
    guard_every: int = 10
    """Steps between guard checks (and one after the last step), at least; see ``guard_checks``."""
    guard_checks: int = 16
    """About this many checks at most: a long schedule checks every ``ceil(steps / guard_checks)`` steps."""
    guard_consistency_weight: float = 0.0
    """Weight of the held-out multi-view consistency (relative to the base's) in the guard's score, beside the
    held-out photometric loss (relative to the base's). 0: measured and recorded, not scored (on the guard scenes
    a weight of 1 picked early, worse weights on a sensor-noise scene: docs/adaptation.md)."""
    guard_max_scale: float | None = None
    """Largest ``|log median(D / D_base)|`` of the held-out keyframes for weights to be kept (0.2 ≈ 22 % scale);
    None = no bound (the guard scenes' best weights drifted up to 0.2 from the base: a bound of 0.2 cost 6 points
    of mean gain there, docs/adaptation.md)."""
    guard_max_change: float | None = None
    """Largest mean per-pixel ``|D − D_base| / D_base`` of the held-out keyframes for weights to be kept; None = no
    bound."""
    guard_min_gain: float = 0.0
    """Adapted weights must beat the base weights' score by this fraction to be kept."""
    guard_patience: int = 0
    """Stop after this many checks in a row without a new best (0 = run the whole schedule)."""
    force: bool = False
    """Keep the last weights even when the guard judged other ones (possibly the base weights) better."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["loss"] = self.loss.to_dict()
        return d

    def check(self) -> None:
        """Raise :class:`ConfigError` for values out of range."""
        if self.steps < 0 or self.subsequence < 1 or self.measurement_frames < 1 or not self.lr > 0:
            raise ConfigError("steps must be >= 0, subsequence and measurement_frames >= 1, lr > 0")
        if self.steps_per_window < 0 or self.min_keyframes < 1 or self.min_train_windows < 1:
            raise ConfigError("steps_per_window must be >= 0, min_keyframes and min_train_windows >= 1")
        if self.guard and (self.guard_block < 2 or self.guard_min_blocks < 1 or self.guard_holdout_every < 1
                           or self.guard_every < 1):
            raise ConfigError("the guard needs guard_block >= 2, guard_min_blocks, guard_holdout_every and "
                              "guard_every >= 1")
        bounds = [b for b in (self.guard_max_scale, self.guard_max_change) if b is not None]
        if not (all(b > 0 for b in bounds) and 0 <= self.guard_min_gain < 1 and self.guard_consistency_weight >= 0):
            raise ConfigError("guard_max_scale and guard_max_change must be positive (or None), "
                              "0 <= guard_min_gain < 1, guard_consistency_weight >= 0")
        for name in ("time_budget", "short_budget"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ConfigError(f"{name} must be a positive number of seconds, got {value}")


@dataclass
class AdaptReport:
    """What an adaptation run did and measured."""

    keyframes: int
    windows: int
    steps: int
    seconds: float
    loss_before: float
    loss_after: float
    photometric_before: float
    photometric_after: float
    losses: list[float] = field(default_factory=list)
    trainable_parameters: int = 0
    amp: str = "off"
    stopped_by_budget: bool = False
    """The time budget ended the steps before the schedule's."""
    planned_steps: int = 0
    """The schedule's steps for this scene (:func:`videomvs.adapt_guard.plan_schedule`)."""
    budget: float | None = None
    """The time budget this scene got."""
    outcome: str = "adapted"
    """``adapted``, ``rolled-back`` (earlier weights were better), ``base`` (the base weights are returned),
    ``forced`` (``force`` kept the last weights), ``refused`` (below the floor), ``unguarded`` (no guard)."""
    message: str = ""
    """The one line that says what the guard (or the floor) decided."""
    guard: dict | None = None
    """The guard's checks (held-out signals per check) and its decision."""

    def to_dict(self) -> dict:
        """The report as JSON-ready values (without the per-step losses; NaN as None)."""
        d = dataclasses.asdict(self)
        d.pop("losses")
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()}


def _mean_loss(objective, frames: SceneFrames, windows: Sequence[Sequence[PlannedKeyframe]],
               weights: SelfSupWeights) -> tuple[float, float]:
    """(mean loss, mean photometric term) over ``windows`` without gradients."""
    losses, photometric = [], []
    with torch.no_grad():
        for w in windows:
            loss, terms = window_loss(objective, frames, w, weights)
            losses.append(float(loss))
            photometric.append(terms["photometric"])
    return float(np.mean(losses)), float(np.mean(photometric))


def recalibrate_norms(objective, frames: SceneFrames, windows: Sequence[Sequence[PlannedKeyframe]],
                      weights: SelfSupWeights) -> int:
    """Re-estimate every BatchNorm's running statistics over ``windows`` of the scene (AdaBN); returns their number."""
    from videomvs.train.batchnorm import recalibrate_batchnorm

    return recalibrate_batchnorm(objective.model, lambda w: window_loss(objective, frames, w, weights), windows)


def _train_windows(objective, frames: SceneFrames, windows: Sequence[Sequence[PlannedKeyframe]],
                   params: list[nn.Parameter], settings: AdaptSettings, steps: int, progress: bool,
                   log: Callable[[str], None], deadline: float | None = None,
                   after_step: Callable[[int], bool] | None = None) -> tuple[list[float], bool]:
    """``steps`` Adam steps, each on a random window (linear warm-up, gradient clipping); a non-finite loss skips
    its step. With a ``deadline`` (``time.perf_counter()`` value) the steps stop when the mean step time says the
    next one would end after it; ``after_step(n)`` (the guard) is called after step n and stops them by returning
    True. Returns the loss of every step taken, and whether the deadline stopped them."""
    from videomvs.log import progress as progress_bar

    optimizer = _adam(params, settings.lr)
    rng = np.random.default_rng(settings.seed)
    losses: list[float] = []
    bar = progress_bar(range(steps), desc="adapt", unit="step", disable=not progress)
    first = time.perf_counter()
    try:
        for step in bar:
            now = time.perf_counter()
            if deadline is not None and step > 0 and now + (now - first) / step > deadline:
                log(f"time budget: stopping after {step} of {steps} steps "
                    f"({(now - first) / step:.2f} s per step on this CPU)")
                return losses, True
            for group in optimizer.param_groups:
                group["lr"] = settings.lr * min(1.0, (step + 1) / max(settings.warmup_steps, 1))
            loss, _ = window_loss(objective, frames, windows[int(rng.integers(len(windows)))], settings.loss)
            value = float(loss.detach())
            if not math.isfinite(value):
                log(f"step {step}: non-finite loss, step skipped")
                continue
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
            optimizer.step()
            losses.append(value)
            if progress and step % 10 == 0:
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
            if after_step is not None and after_step(step + 1):
                log(f"guard: stopping after {step + 1} of {steps} steps ({settings.guard_patience} checks without "
                    "a better held-out score)")
                break
    finally:
        bar.close()
    return losses, False


def _refused(keyframes: int, windows: int, reason: str, start: float, log: Callable[[str], None]) -> AdaptReport:
    """The report of a scene below the floor: nothing trained, the base weights returned."""
    message = f"adapt refused: {reason}; the base weights are returned unchanged"
    log(message)
    nan = float("nan")
    return AdaptReport(keyframes=keyframes, windows=windows, steps=0, seconds=time.perf_counter() - start,
                       loss_before=nan, loss_after=nan, photometric_before=nan, photometric_after=nan,
                       outcome="refused", message=message)


def adapt_model(model, scene, settings: AdaptSettings = AdaptSettings(), *, network_size: tuple[int, int],
                crop: bool = False, progress: bool = True, log: Callable[[str], None] = logger.info,
                on_check: Callable[[int, nn.Module], None] | None = None) -> AdaptReport:
    """Adapt ``model`` in place to ``scene`` with the self-supervised losses, guarded by held-out keyframes.

    Args:
        model: a :class:`~videomvs.models.PairNet` or :class:`~videomvs.models.FusionNet` (float32).
        scene: the :class:`~videomvs.data.scene.Scene` (its ground truth, if any, is not read).
        settings: schedule, learning rate, parameter set, window length, loss weights, guard.
        network_size: (width, height) network input (as ``predict``).
        crop: centre-crop as ``predict --crop``.
        progress: show a progress bar.
        log: where progress lines go (default: the ``videomvs`` logger, INFO; the commands pass ``print``).
        on_check: called with (step, model) after each guard check (the benchmark scores the weights there).
    Returns:
        The :class:`AdaptReport`; ``model`` holds the weights it names (``outcome``): the best the guard saw, the
        base weights, or with ``force`` the last ones.
    Raises:
        SceneError: the scene has no keyframe with a measurement frame.
    """
    from videomvs.adapt_guard import plan_schedule, split_holdout

    start = time.perf_counter()
    settings.check()
    segments = keyframe_plan(scene.world_T_cam, settings.measurement_frames)
    windows = make_windows(segments, settings.subsequence)
    if not windows:
        raise SceneError(f"{scene.root}: no keyframe with a measurement frame (the camera must move about 10 cm "
                         "between two frames with valid poses); nothing to adapt to")
    keyframes = sum(len(s) for s in segments)
    split = split_holdout(segments, settings.subsequence, settings.guard_holdout_every if settings.guard else 0,
                          settings.guard_block, settings.guard_min_blocks, settings.guard_max_blocks)
    schedule = plan_schedule(keyframes, split, settings)
    if schedule.refused:
        return _refused(keyframes, len(windows), schedule.refused, start, log)
    every = [w for w in split.train] + [b for b in split.holdout]
    needed = {k.index for w in every for k in w} | {m for w in every for k in w for m in k.measurement_indices}
    frames = load_frames(scene, sorted(needed), network_size, crop=crop)
    report = _adapt_frames(model, frames, split, schedule, settings, start, progress, log, on_check)
    report.keyframes, report.windows = keyframes, len(split.train)
    return report


def _adapt_frames(model, frames: SceneFrames, split, schedule, settings: AdaptSettings, start: float,
                  progress: bool, log: Callable[[str], None], on_check) -> AdaptReport:
    """The steps of :func:`adapt_model` on loaded frames, with the guard's checks; the model ends with the chosen
    weights."""
    from videomvs.adapt_guard import HoldoutGuard, checks_due, describe_outcome
    from videomvs.train.data import evenly_spaced
    from videomvs.train.objectives import make_objective

    device = next(model.parameters()).device
    amp_dtype = amp_dtype_for(settings.amp, device)
    layout = torch.channels_last if device.type == "cpu" else torch.contiguous_format
    model.to(memory_format=layout)  # oneDNN's convolutions want NHWC end to end (bf16, and float32 on AVX2 too)
    objective = make_objective(model, model.network_name, amp_dtype=amp_dtype)
    model.eval()
    evaluation = evenly_spaced(split.train, settings.eval_windows)
    guard = HoldoutGuard(objective, frames, split.holdout, settings) if settings.guard else None
    flags = [p.requires_grad for p in model.parameters()]
    state = {"last_check": 0}

    def check(step: int) -> bool:
        guard.check(step, model)
        state["last_check"] = step
        if on_check is not None:
            on_check(step, model)
        return guard.should_stop()

    try:
        measured = time.perf_counter()
        if guard is not None:
            check(0)
        if settings.params == "norm":
            recalibrate_norms(objective, frames, split.train[:: max(1, len(split.train) // 32)], settings.loss)
        params = select_parameters(model, settings.params)
        loss_before, photometric_before = _mean_loss(objective, frames, evaluation, settings.loss)
        deadline = None  # the final measurement (and check) takes as long as the first ones did
        if schedule.budget is not None:
            deadline = start + schedule.budget - (time.perf_counter() - measured)
        log(f"adapting {sum(p.numel() for p in params):,} parameters ({settings.params}) on {len(frames.rows)} "
            f"frames, {len(split.train)} training windows of {settings.subsequence}, "
            f"{sum(len(b) for b in split.holdout)} held-out keyframes; {schedule.steps} steps at most in "
            f"{schedule.budget or math.inf:.0f} s; precision {_amp_line(settings.amp, amp_dtype, device)}; "
            f"loss before {loss_before:.4f}")
        every = max(settings.guard_every, math.ceil(schedule.steps / max(settings.guard_checks, 1)))
        after = (lambda n: check(n) if checks_due(n, every) else False) if guard else None
        losses, stopped = _train_windows(objective, frames, split.train, params, settings, schedule.steps,
                                         progress, log, deadline, after)
        if guard is not None and state["last_check"] != len(losses) and losses:
            check(len(losses))
    finally:
        for p, flag in zip(model.parameters(), flags):
            p.requires_grad_(flag)
    outcome, message = "unguarded", ""
    if guard is not None:
        outcome, message = describe_outcome(guard, settings.force, len(losses))
        if outcome != "forced":
            guard.restore(model)
        log(message)
    model.to(memory_format=torch.contiguous_format).eval()
    loss_after, photometric_after = _mean_loss(objective, frames, evaluation, settings.loss)
    seconds = time.perf_counter() - start
    log(f"loss after {loss_after:.4f} ({len(losses)} steps, {seconds:.0f} s)")
    return AdaptReport(keyframes=0, windows=0, steps=len(losses), seconds=seconds, loss_before=loss_before,
                       loss_after=loss_after, photometric_before=photometric_before,
                       photometric_after=photometric_after, losses=losses,
                       trainable_parameters=int(sum(p.numel() for p in params)),
                       amp={None: "off", torch.bfloat16: "bf16"}.get(amp_dtype, str(amp_dtype)),
                       stopped_by_budget=stopped, planned_steps=schedule.steps, budget=schedule.budget,
                       outcome=outcome, message=message,
                       guard=guard.summary(outcome, settings.force) if guard is not None else None)


def adapted_provenance(base_path: Path, base_meta: dict, scene_root: Path, settings: AdaptSettings,
                       report: AdaptReport, network_size: tuple[int, int]) -> dict[str, Any]:
    """Provenance of adapted weights: the base file (path, SHA-256, its provenance), the scene, the settings, the
    report (steps, wall time, loss before/after, the guard's checks) and the time; ``outcome`` says whether the
    weights are adapted or the base ones (the guard fired, or the scene was below the floor); ``input_size`` and
    ``preset`` are kept on top so that ``predict`` runs the adapted file at the base's size."""
    base = dict(base_meta.get("provenance") or {})
    source = f"self-supervised adaptation (videomvs adapt) of {base_path.name}"
    if report.outcome in ("base", "refused"):
        source = f"{base_path.name} unchanged: videomvs adapt kept the base weights ({report.message})"
    return {
        "source": source,
        "input_size": list(network_size),
        **({"preset": base["preset"]} if base.get("preset") else {}),
        "adaptation": {
            "scene": str(Path(scene_root).resolve()),
            "base_weights": str(Path(base_path).resolve()),
            "base_sha256": sha256_file(base_path),
            "settings": settings.to_dict(),
            "report": report.to_dict(),
            "outcome": report.outcome,
            "guard_message": report.message,
            "ground_truth_used": False,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
        "base_provenance": base,
    }


ADAPTED_FILE = "adapted.safetensors"
"""The adapted weights ``predict --adapt offline`` writes into its output folder (with their provenance)."""


def adapt_for_predict(cfg, model, weights_path: Path, meta: dict, size: tuple[int, int], folder: Path,
                      log: Callable[[str], None] = logger.info) -> AdaptReport:
    """``predict --adapt offline``: adapt ``model`` in place to ``cfg.scene`` with the guard (the
    :class:`AdaptSettings` defaults, ``--measurement-frames``, ``--adapt-force``) and write the weights it ends with
    to ``folder / ADAPTED_FILE`` (``folder`` is predict's temporary output folder: the file appears with the other
    outputs or not at all). The model is adapted in float32 and handed back in its own dtype.

    Args:
        cfg: ``predict``'s options; model: the network (adapted in place); weights_path, meta: its weights file and
            metadata; size: (width, height) network input; folder: where the adapted weights are written.
        log: where progress lines go (default: the ``videomvs`` logger, INFO; ``predict`` passes ``print``).

    Returns:
        The adaptation's report.
    """
    from videomvs.weights import save_weights

    scene = load_scene_without_depth(cfg.scene, max_frames=cfg.max_frames)
    dtype = next(model.parameters()).dtype
    model.float()
    settings = AdaptSettings(measurement_frames=cfg.measurement_frames, force=cfg.adapt_force)
    report = adapt_model(model, scene, settings, network_size=size, crop=cfg.crop, progress=cfg.progress, log=log)
    save_weights(model, folder / ADAPTED_FILE,
                 provenance=adapted_provenance(weights_path, meta, cfg.scene, settings, report, size))
    model.to(dtype)
    return report


# ----------------------------------------------------------------------------------------------------------
# online adaptation lives in videomvs.adapt_online; its names are served from here too (imported on first use, so
# that either module can be imported first)

_ONLINE_NAMES = ("OnlineAdaptSettings", "OnlineAdaptStats", "OnlineAdapter", "online_lr", "check_predict_adapt",
                 "online_adapter_for")


def __getattr__(name: str) -> Any:
    """``from videomvs.adapt import OnlineAdapter`` (and the other online names) from :mod:`videomvs.adapt_online`."""
    if name in _ONLINE_NAMES:
        from videomvs import adapt_online

        return getattr(adapt_online, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
