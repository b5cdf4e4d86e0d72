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

import contextlib
import copy
import dataclasses
import math
import os
import statistics
import tempfile
import time
from collections import deque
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
from videomvs.train.selfsup import (
    SelfSupWeights, denormalize_image, depth_consistency, identity_error, selfsup_loss,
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
    objective, frames: SceneFrames, window: Sequence[PlannedKeyframe], weights: SelfSupWeights
) -> tuple[torch.Tensor, dict[str, float]]:
    """Self-supervised loss of a window of consecutive keyframes, averaged over its keyframes.

    Args:
        objective: a :func:`videomvs.train.objectives.make_objective` module of the model (its batched features and
            precision contexts are used; its supervised loss is not).
        frames: the preprocessed frames (every keyframe of the window and its measurement frames).
        window: the keyframes, in stream order (the fusion network carries its state through them).
        weights: loss weights.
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
    """Adam steps (one window each); on tuning scenes twice the steps per keyframe of the earlier 240 gained more
    (docs/adaptation.md)."""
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
    """Evenly spaced windows on which the loss is measured before and after."""
    seed: int = 0
    """Seed of the window order."""
    time_budget: float | None = 290.0
    """Wall-clock budget of the whole run in seconds (frames loaded, losses measured, steps): the steps stop when
    the next one and the final loss measurement would not fit, so that the run takes about this long on any CPU
    (290 s, so that the command with its start-up stays within 5 minutes: on HoloLens all 480 steps fit on a 2-core
    AMX Xeon, about 390 on a 2-core AVX2-only EPYC; docs/adaptation.md). None = no budget."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["loss"] = self.loss.to_dict()
        return d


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
    """The time budget ended the steps before ``settings.steps``."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("losses")
        return d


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
                   params: list[nn.Parameter], settings: AdaptSettings, progress: bool,
                   log: Callable[[str], None], deadline: float | None = None) -> tuple[list[float], bool]:
    """``settings.steps`` Adam steps, each on a random window (linear warm-up, gradient clipping); a non-finite
    loss skips its step. With a ``deadline`` (``time.perf_counter()`` value) the steps stop when the mean step time
    says the next one would end after it. Returns the loss of every step taken, and whether the deadline stopped
    them."""
    from tqdm import tqdm

    optimizer = _adam(params, settings.lr)
    rng = np.random.default_rng(settings.seed)
    losses: list[float] = []
    bar = tqdm(range(settings.steps), desc="adapt", unit="step", disable=not progress)
    first = time.perf_counter()
    try:
        for step in bar:
            now = time.perf_counter()
            if deadline is not None and step > 0 and now + (now - first) / step > deadline:
                log(f"time budget: stopping after {step} of {settings.steps} steps "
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
    finally:
        bar.close()
    return losses, False


def adapt_model(model, scene, settings: AdaptSettings = AdaptSettings(), *, network_size: tuple[int, int],
                crop: bool = False, progress: bool = True, log: Callable[[str], None] = print) -> AdaptReport:
    """Adapt ``model`` in place to ``scene`` with the self-supervised losses.

    Args:
        model: a :class:`~videomvs.models.PairNet` or :class:`~videomvs.models.FusionNet` (float32).
        scene: the :class:`~videomvs.data.scene.Scene` (its ground truth, if any, is not read).
        settings: steps, learning rate, parameter set, window length, loss weights.
        network_size: (width, height) network input (as ``predict``).
        crop: centre-crop as ``predict --crop``.
        progress: show a progress bar.
        log: where progress lines go.
    Returns:
        The :class:`AdaptReport` (loss before and after on fixed windows, wall time).
    Raises:
        SceneError: the scene has no keyframe with a measurement frame.
    """
    from videomvs.train.data import evenly_spaced
    from videomvs.train.objectives import make_objective

    start = time.perf_counter()
    if settings.steps < 0 or settings.subsequence < 1 or settings.measurement_frames < 1 or settings.lr <= 0:
        raise ConfigError("steps must be >= 0, subsequence and measurement_frames >= 1, lr > 0")
    segments = keyframe_plan(scene.world_T_cam, settings.measurement_frames)
    windows = make_windows(segments, settings.subsequence)
    if not windows:
        raise SceneError(f"{scene.root}: no keyframe with a measurement frame (the camera must move about 10 cm "
                         "between two frames with valid poses); nothing to adapt to")
    needed = {k.index for w in windows for k in w} | {m for w in windows for k in w for m in k.measurement_indices}
    frames = load_frames(scene, sorted(needed), network_size, crop=crop)
    device = next(model.parameters()).device
    amp_dtype = amp_dtype_for(settings.amp, device)
    layout = torch.channels_last if device.type == "cpu" else torch.contiguous_format
    model.to(memory_format=layout)  # oneDNN's convolutions want NHWC end to end (bf16, and float32 on AVX2 too)
    objective = make_objective(model, model.network_name, amp_dtype=amp_dtype)
    model.eval()
    evaluation = evenly_spaced(windows, settings.eval_windows)
    flags = [p.requires_grad for p in model.parameters()]
    try:
        if settings.params == "norm":
            recalibrate_norms(objective, frames, windows[:: max(1, len(windows) // 32)], settings.loss)
        params = select_parameters(model, settings.params)
        measured = time.perf_counter()
        loss_before, photometric_before = _mean_loss(objective, frames, evaluation, settings.loss)
        deadline = None  # the final measurement takes as long as the first one did
        if settings.time_budget is not None:
            deadline = start + settings.time_budget - (time.perf_counter() - measured)
        log(f"adapting {sum(p.numel() for p in params):,} parameters ({settings.params}) on {len(needed)} frames, "
            f"{sum(len(s) for s in segments)} keyframes, {len(windows)} windows of {settings.subsequence}; "
            f"precision {_amp_line(settings.amp, amp_dtype, device)}; loss before {loss_before:.4f}")
        losses, stopped = _train_windows(objective, frames, windows, params, settings, progress, log, deadline)
    finally:
        for p, flag in zip(model.parameters(), flags):
            p.requires_grad_(flag)
        model.to(memory_format=torch.contiguous_format).eval()
    loss_after, photometric_after = _mean_loss(objective, frames, evaluation, settings.loss)
    seconds = time.perf_counter() - start
    log(f"loss after {loss_after:.4f} ({len(losses)} steps, {seconds:.0f} s)")
    return AdaptReport(keyframes=sum(len(s) for s in segments), windows=len(windows), steps=len(losses),
                       seconds=seconds, loss_before=loss_before, loss_after=loss_after,
                       photometric_before=photometric_before, photometric_after=photometric_after, losses=losses,
                       trainable_parameters=int(sum(p.numel() for p in params)),
                       amp={None: "off", torch.bfloat16: "bf16"}.get(amp_dtype, str(amp_dtype)),
                       stopped_by_budget=stopped)


def adapted_provenance(base_path: Path, base_meta: dict, scene_root: Path, settings: AdaptSettings,
                       report: AdaptReport, network_size: tuple[int, int]) -> dict[str, Any]:
    """Provenance of adapted weights: the base file (path, SHA-256, its provenance), the scene, the settings, the
    report (steps, wall time, loss before/after) and the time; ``input_size`` and ``preset`` are kept on top so that
    ``predict`` runs the adapted file at the base's size."""
    base = dict(base_meta.get("provenance") or {})
    return {
        "source": f"self-supervised adaptation (videomvs adapt) of {base_path.name}",
        "input_size": list(network_size),
        **({"preset": base["preset"]} if base.get("preset") else {}),
        "adaptation": {
            "scene": str(Path(scene_root).resolve()),
            "base_weights": str(Path(base_path).resolve()),
            "base_sha256": sha256_file(base_path),
            "settings": settings.to_dict(),
            "report": report.to_dict(),
            "ground_truth_used": False,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
        "base_provenance": base,
    }


# ----------------------------------------------------------------------------------------------------------
# online adaptation

@dataclass
class OnlineAdaptSettings:
    """What online adaptation does per keyframe."""

    params: ParamSet = "decoder-cell"
    """Which parameters learn (:func:`select_parameters`)."""
    lr: float = 1e-4
    """Adam learning rate (peak, see ``warmup`` and ``decay``; 3e-4, chosen for the v1 weights, broke 4 of 14
    tuning scenes with the v3 weights)."""
    steps: int = 1
    """Adam steps per adapted keyframe (after predicting it)."""
    every: int = 1
    """Adapt on every N-th keyframe only (1 = each keyframe): the cost per keyframe falls by N."""
    redecode: bool = True
    """After the update, decode the keyframe again with the updated cell and decoder (``decoder-cell`` only, from
    its captured encoder outputs): its own update then improves its output, which is returned after the update
    (on the HoloLens prefix abs-rel 0.1889 against 0.2063 without, for ≈ 25 ms more per keyframe)."""
    replay: int = 0
    """Earlier keyframes (drawn from the last ``memory``) added to each update's loss: the update then does not
    follow the current view alone. Off by default: with ``anchor`` it gained about as much on the tuning scenes
    and each replayed keyframe costs one more forward and backward pass."""
    memory: int = 30
    """Recent keyframe samples kept for ``replay`` (images, cached features, poses, start state)."""
    warmup: int = 20
    """Updates of linear learning-rate warm-up (1 = none). Adam's first steps move every weight by about the
    learning rate, and without a warm-up they spoiled the first keyframes of some tuning scenes."""
    decay: float = 0.0
    """The learning rate after u updates is ``lr / (1 + u / decay)``; 0 = constant (the default: ``anchor``
    is what keeps long sequences from drifting)."""
    anchor: float = 0.2
    """Pull towards the base weights: before each keyframe's update the weights become ``base + (1 − anchor) ×
    (weights − base)``. 0 = free running (the updates accumulate); 1 = every keyframe starts again from the base
    weights, so that each update (and the re-decode) serves its own keyframe only and nothing can drift."""
    base_check: bool = True
    """Before each update, score the keyframe (not yet trained on) with the base weights as well: when they give
    a lower self-supervised loss than the adapted ones, the adaptation is hurting this scene, so the weights go
    back to the base ones (Adam's moments reset) and the keyframe is not stepped on. Costs one more cell, decoder
    and loss forward per keyframe, without gradients."""
    accept_check: bool = False
    """After the update, score the re-decoded keyframe (``redecode``) with the same loss: when the step raised its
    loss, the step is undone (the weights before it are put back) and the keyframe's first prediction is returned.
    Costs one loss evaluation without gradients per keyframe."""
    base_margin: float = 0.0
    """The base weights must be better by this fraction of the loss to trigger ``base_check``'s reset."""
    loss: SelfSupWeights = field(default_factory=SelfSupWeights)
    """Loss weights."""
    spike_factor: float = 3.0
    """A keyframe whose loss exceeds this × the median of the recent ones restores the last good weights."""
    spike_window: int = 20
    """Number of recent losses whose median the guard compares with."""
    spike_warmup: int = 5
    """Keyframes before the guard starts comparing."""
    grad_clip: float = 1.0
    """Gradient-norm clipping."""
    amp: AmpMode = "auto"
    """Autocast of the update's convolutions (``bf16`` ≈ 2× faster decoder backward on CPUs with AMX); the
    prediction itself stays in the predictor's dtype."""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["loss"] = self.loss.to_dict()
        return d


def online_lr(settings: OnlineAdaptSettings, updates: int) -> float:
    """The learning rate of update number ``updates`` (0-based): linear warm-up, then ``lr / (1 + u / decay)``."""
    lr = settings.lr * min(1.0, (updates + 1) / max(settings.warmup, 1))
    return lr / (1.0 + updates / settings.decay) if settings.decay > 0 else lr


@dataclass
class OnlineAdaptStats:
    """Counters of an online run: updates made, weights restored by the guard, and each keyframe's loss."""

    updates: int = 0
    restores: int = 0
    resets: int = 0
    """Returns to the base weights by ``base_check``."""
    rejected: int = 0
    """Steps undone by ``accept_check``."""
    seconds: float = 0.0
    losses: list[float] = field(default_factory=list)
    base_losses: list[float] = field(default_factory=list)
    """The base weights' loss of each checked keyframe (``base_check``)."""

    def to_dict(self) -> dict:
        return {"updates": self.updates, "restores": self.restores, "resets": self.resets, "rejected": self.rejected,
                "seconds": round(self.seconds, 3),
                "mean_loss_first_quarter": _quarter_mean(self.losses, 0),
                "mean_loss_last_quarter": _quarter_mean(self.losses, 3)}


def _quarter_mean(values: Sequence[float], quarter: int) -> float | None:
    n = len(values)
    part = list(values[quarter * n // 4:(quarter + 1) * n // 4]) if n >= 4 else list(values)
    return float(np.mean(part)) if part else None


@dataclass
class _OnlineSample:
    """One keyframe of the stream for an online update (normal tensors copied from the predictor's buffer)."""

    image_b3hw: torch.Tensor
    world_T_cam: torch.Tensor
    K_b33: torch.Tensor
    src_images: list[torch.Tensor]
    src_poses: list[torch.Tensor]
    state: Any
    rgb_b3hw: torch.Tensor | None = None
    """The keyframe as RGB in 0..1 (loss input)."""
    src_rgb: list[torch.Tensor] = field(default_factory=list)
    """The measurement frames as RGB in 0..1."""
    identity: torch.Tensor | None = None
    """The auto-mask's unwarped error (:func:`videomvs.train.selfsup.identity_error`), computed once."""
    encoded: tuple[list[torch.Tensor], torch.Tensor] | None = None
    """(skips, bottleneck) of the frozen encoder (``decoder-cell``), computed once."""


def _detached_clone(x: torch.Tensor) -> torch.Tensor:
    """A normal (autograd-usable) copy of a tensor made under inference mode."""
    return x.detach().clone()


class OnlineAdapter:
    """:class:`~videomvs.online.OnlineDepthPredictor` that adapts its network while it streams.

    :meth:`step` has the predictor's signature: the frame is predicted first (with the weights as they are), then,
    for every ``every``-th keyframe, ``settings.steps`` Adam steps are taken on the self-supervised loss of that
    keyframe (its measurement frames from the predictor's buffer, the warm recurrent state its prediction started
    from) plus ``replay`` earlier keyframes drawn from a memory of the last ``memory`` ones; the next keyframes see
    the updated weights. With ``decoder-cell`` the frozen part's outputs (features, cost volume, encoder skips and
    bottleneck) are computed once per keyframe, so an update runs only the cell, the decoder and the loss. A loss
    that is non-finite or above ``spike_factor`` × the median of the last ``spike_window`` ones is not stepped
    on: the weights that gave the last healthy loss are restored and Adam's moments reset (after a non-finite loss
    the fusion state is dropped too).

    Args:
        predictor: the predictor, unprepared (``float32-exact`` or ``float64``: the prepared ``float32`` and
            ``bfloat16`` predictors run a folded copy of the network).
        settings: the settings.
    Raises:
        ConfigError: a prepared (float32 / bfloat16) predictor, or bad settings.
    """

    def __init__(self, predictor, settings: OnlineAdaptSettings = OnlineAdaptSettings()) -> None:
        if getattr(predictor, "precision", None) is not None and predictor.precision.prepared:
            raise ConfigError(f"online adaptation needs the network as it is (dtype float32-exact or float64): "
                              f"{predictor.precision.name} runs a folded copy of the network that cannot be trained")
        if settings.steps < 0 or settings.every < 1 or settings.lr <= 0 or settings.spike_factor <= 1:
            raise ConfigError("online adaptation needs steps >= 0, every >= 1, lr > 0 and spike_factor > 1")
        if not 0.0 <= settings.anchor <= 1.0:
            raise ConfigError(f"online adaptation needs 0 <= anchor <= 1, got {settings.anchor}")
        self.predictor = predictor
        self.settings = settings
        self.model = predictor.model
        self.params = select_parameters(self.model, settings.params)
        self.frozen_features = settings.params == "decoder-cell"
        self.optimizer = _adam(self.params, settings.lr)
        self.recent: deque[float] = deque(maxlen=settings.spike_window)
        self.stats = OnlineAdaptStats()
        self._good = [p.detach().clone() for p in self.params]
        self._base_model = None
        if settings.base_check:  # a frozen copy of the starting weights, to score each keyframe with
            self._base_model = copy.deepcopy(self.model).requires_grad_(False)
            names = {id(p): name for name, p in self.model.named_parameters()}
            frozen = dict(self._base_model.named_parameters())
            self._base = [frozen[names[id(p)]].detach() for p in self.params]  # the same tensors, not a 2nd copy
        elif settings.anchor > 0:
            self._base = [p.detach().clone() for p in self.params]
        else:
            self._base = []
        self._keyframes = 0
        self.memory: deque[_OnlineSample] = deque(maxlen=settings.memory)
        self._rng = np.random.default_rng(0)
        from videomvs.train.objectives import make_objective

        objective = make_objective(self.model, self.model.network_name,
                                   amp_dtype=amp_dtype_for(settings.amp, predictor.device))
        self._hooks = objective.hooks(torch.empty(0, device=predictor.device))  # the training step's precision

    def __getattr__(self, name: str) -> Any:  # the predictor's attributes (state, buffer, last_event, …)
        if name in ("predictor", "settings"):
            raise AttributeError(name)
        return getattr(self.predictor, name)

    def step(self, image_rgb: np.ndarray, world_T_cam: np.ndarray | None, *, K_33: np.ndarray | None = None,
             index: int | None = None, name: str | None = None):
        """:meth:`videomvs.online.OnlineDepthPredictor.step`, then the adaptation steps for a keyframe."""
        previous_state = self.predictor.state
        with self._capturing_encoder() as encoded:
            prediction = self.predictor.step(image_rgb, world_T_cam, K_33=K_33, index=index, name=name)
        if prediction is None:
            if self.predictor.last_event is KeyframeEvent.TRACKING_LOST:
                self.memory.clear()
            return None
        sample = self._sample(previous_state, encoded[-1] if encoded else None)
        self._keyframes += 1
        if self.settings.steps > 0 and (self._keyframes - 1) % self.settings.every == 0:
            start = time.perf_counter()
            self._pull_to_base()
            updated, resets = False, self.stats.resets
            for _ in range(self.settings.steps):
                if not self._adapt_once(sample):
                    break
                updated = True
            updated = updated or self.stats.resets > resets  # a reset to the base weights changes the output too
            if updated and self.settings.redecode and sample.encoded is not None:
                prediction = self._redecode(prediction, sample, stepped=self.stats.resets == resets)
            self.stats.seconds += time.perf_counter() - start
        if self.settings.replay:
            self.memory.append(sample)
        return prediction

    @torch.no_grad()
    def _redecode(self, prediction, sample: _OnlineSample, *, stepped: bool = True):
        """The keyframe's depth (and the fusion state it passes on) again, from its encoder outputs, with the
        updated cell and decoder. With ``accept_check``, a step (``stepped``) that raised the keyframe's loss is
        undone and ``prediction`` is returned as it was."""
        model, image, K, pose = self.model, sample.image_b3hw, sample.K_b33, sample.world_T_cam
        skips, bottom = sample.encoded
        hidden = cell = None
        if self.predictor.is_fusion:
            hidden, cell, _ = model.fuse(bottom, sample.state, pose, K, tuple(image.shape[-2:]))
            bottom = hidden
        decoded = model.decode(image, skips, bottom.to(skips[0].dtype))
        if self.settings.accept_check and stepped and self.stats.losses:
            if not float(self._keyframe_loss(sample, decoded.inverse_depths)) <= self.stats.losses[-1]:
                self._load_params(self._good)  # the step made this keyframe worse: undo it (Adam's moments stay)
                self.stats.rejected += 1
                return prediction
        depth = decoded.depth_full
        if self.predictor.is_fusion:
            from videomvs.models import FusionState

            self.predictor.state = FusionState(hidden=hidden, cell=cell, depth_b1hw=depth.to(K.dtype),
                                               world_T_cam=pose)
        return dataclasses.replace(prediction, depth_hw=depth[0, 0].float().cpu().numpy())

    @contextlib.contextmanager
    def _capturing_encoder(self):
        """With ``decoder-cell``: keep what the prediction's encoder returns (skips, bottleneck), so that the update
        need not run the frozen part again. Yields the list the outputs are appended to."""
        captured: list[tuple[list[torch.Tensor], torch.Tensor]] = []
        if not self.frozen_features:
            yield captured
            return
        encode = self.model.encode

        def capture(features, cost_volume_bdhw):
            out = encode(features, cost_volume_bdhw)
            captured.append(out)
            return out

        self.model.encode = capture  # an instance attribute shadowing the method, removed below
        try:
            yield captured
        finally:
            del self.model.encode

    def _sample(self, previous_state, encoded=None) -> _OnlineSample:
        """The newest keyframe, its measurement frames and the state its prediction started from (copies).

        Args:
            previous_state: the fusion state the keyframe's prediction started from.
            encoded: the (skips, bottleneck) the prediction computed (``decoder-cell``), else recomputed here.
        """
        from videomvs.models import FusionState

        predictor = self.predictor
        key = predictor.buffer.newest().payload
        measurements = [m.payload for m in predictor.buffer.measurement_frames(predictor.n_measurement)]
        state = None
        if previous_state is not None and predictor.is_fusion:
            state = FusionState(*(_detached_clone(t) for t in (previous_state.hidden, previous_state.cell,
                                                                previous_state.depth_b1hw, previous_state.world_T_cam)))
        sample = _OnlineSample(
            image_b3hw=_detached_clone(key.image_b3hw), world_T_cam=_detached_clone(key.world_T_cam),
            K_b33=_detached_clone(key.K_b33), src_images=[_detached_clone(m.image_b3hw) for m in measurements],
            src_poses=[_detached_clone(m.world_T_cam) for m in measurements], state=state)
        dtype = sample.K_b33.dtype
        sample.rgb_b3hw = denormalize_image(sample.image_b3hw.to(dtype))
        sample.src_rgb = [denormalize_image(src.to(dtype)) for src in sample.src_images]
        if self.settings.loss.automask:
            sample.identity = identity_error(sample.rgb_b3hw, sample.src_rgb, self.settings.loss.ssim_alpha)
        if self.frozen_features and encoded is not None:  # the prediction's own encoder outputs
            skips, bottom = encoded
            sample.encoded = ([_detached_clone(t) for t in skips], _detached_clone(bottom))
        elif self.frozen_features:  # features, FPN and encoder do not learn: their outputs are computed once
            model = self.model
            with torch.no_grad():
                features = model.features(sample.image_b3hw)
                cost = model.cost_volume(features[0], [_detached_clone(m.half_features) for m in measurements],
                                         sample.world_T_cam, sample.src_poses, sample.K_b33)
                sample.encoded = model.encode(features, cost.to(features[0].dtype))
        return sample

    def _sample_loss(self, sample: _OnlineSample, model: nn.Module | None = None) -> torch.Tensor:
        """Self-supervised loss of one keyframe sample with the current weights (differentiable), or with
        ``model``'s."""
        model = self.model if model is None else model
        image, K, pose = sample.image_b3hw, sample.K_b33, sample.world_T_cam
        if sample.encoded is not None:  # decoder-cell: only the recurrent cell and the decoder run
            skips, bottom = sample.encoded
            if self.predictor.is_fusion:
                bottom, _, _ = model.fuse(bottom, sample.state, pose, K, tuple(image.shape[-2:]))
            with self._hooks.convs():
                inverse_depths = model.decode(image, skips, bottom.to(skips[0].dtype)).inverse_depths
        else:
            with self._hooks.convs():
                features = model.features(image)
                src_halves = [model.features(src)[0] for src in sample.src_images]
            inverse_depths = model.step(features, src_halves, pose, sample.src_poses, K, image, sample.state,
                                        hooks=self._hooks).depth.inverse_depths
        return self._keyframe_loss(sample, inverse_depths)

    def _keyframe_loss(self, sample: _OnlineSample, inverse_depths: list[torch.Tensor]) -> torch.Tensor:
        """:func:`~videomvs.train.selfsup.selfsup_loss` of the keyframe's predicted inverse depths (all scales)."""
        K = sample.K_b33
        src_T_refs = [geometry.relative_pose(p, sample.world_T_cam) for p in sample.src_poses]
        loss, _ = selfsup_loss(sample.rgb_b3hw, sample.src_rgb, [inv.to(K.dtype) for inv in inverse_depths],
                               src_T_refs, K, self.settings.loss, identity_error_b1hw=sample.identity)
        return loss

    def _adapt_once(self, sample: _OnlineSample) -> bool:
        """One guarded Adam step on ``sample`` and ``replay`` earlier keyframes; False when the base check or the
        loss-spike guard put other weights back instead."""
        s = self.settings
        base_value = None
        if s.base_check:
            with torch.no_grad():
                base_value = float(self._sample_loss(sample, self._base_model))
            self.stats.base_losses.append(base_value)
        loss = self._sample_loss(sample)
        value = float(loss.detach())  # the guard watches the current keyframe
        if base_value is not None and math.isfinite(value) and base_value < (1.0 - s.base_margin) * value:
            self.reset_to_base()
            self.stats.losses.append(base_value)
            self.recent.append(base_value)
            return False
        spike = not math.isfinite(value) or (
            len(self.recent) >= s.spike_warmup and value > s.spike_factor * statistics.median(self.recent))
        self.stats.losses.append(value)
        if spike:
            self.restore_last_good()
            if not math.isfinite(value):
                self.predictor.state = None  # a state made by broken weights is not worth keeping
            return False
        self._good = [p.detach().clone() for p in self.params]
        self.recent.append(value)
        if self.settings.replay and self.memory:
            picks = self._rng.choice(len(self.memory), size=min(self.settings.replay, len(self.memory)), replace=False)
            for k in picks:
                loss = loss + self._sample_loss(self.memory[int(k)])
            loss = loss / (1 + len(picks))
        for group in self.optimizer.param_groups:
            group["lr"] = online_lr(s, self.stats.updates)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, s.grad_clip)
        self.optimizer.step()
        self.stats.updates += 1
        return True

    @torch.no_grad()
    def _pull_to_base(self) -> None:
        """``weights ← base + (1 − anchor)·(weights − base)`` (nothing when ``anchor`` is 0)."""
        a = self.settings.anchor
        if a == 0.0:
            return
        for p, base in zip(self.params, self._base):
            p.copy_(base) if a == 1.0 else p.lerp_(base, a)

    @torch.no_grad()
    def _load_params(self, values: Sequence[torch.Tensor]) -> None:
        """Copy ``values`` into the trainable parameters (same order)."""
        for p, value in zip(self.params, values):
            p.copy_(value)

    def reset_to_base(self) -> None:
        """Put back the base weights (the ones the stream started with) and reset Adam's moments."""
        self._load_params(self._base)
        self._good = list(self._base)  # read only: the next healthy step replaces the list
        self.optimizer = _adam(self.params, self.settings.lr)
        self.stats.resets += 1

    def restore_last_good(self) -> None:
        """Put back the weights of the last keyframe whose loss passed the guard and reset Adam's moments."""
        self._load_params(self._good)
        self.optimizer = _adam(self.params, self.settings.lr)
        self.stats.restores += 1


def check_predict_adapt(cfg) -> None:
    """``predict --adapt online``: refuse the options it does not work with, before any output exists.

    Raises:
        ConfigError: with ``--keyframes`` (bulk mode), ``--dtype bfloat16``, ``--backend onnxruntime``, a
            non-positive ``--adapt-lr`` or ``--adapt-every`` below 1.
    """
    if cfg.adapt not in ("off", "online"):
        raise ConfigError(f"--adapt must be off or online, got {cfg.adapt!r}")
    if cfg.keyframes is not None:
        raise ConfigError("--adapt online streams the scene through the online keyframe buffer: leave --keyframes out")
    if cfg.dtype == "bfloat16":
        raise ConfigError("--adapt online needs --dtype auto, float32 or float64 (bfloat16 runs a folded copy of the "
                          "network that cannot be trained; auto and float32 run the network as it is, float32-exact, "
                          "with --adapt online); its updates use bf16 autocast where the CPU has it")
    if getattr(cfg, "backend", "torch") != "torch":
        raise ConfigError("--adapt online trains the PyTorch network: it needs --backend torch")
    if not cfg.adapt_lr > 0 or cfg.adapt_every < 1 or cfg.adapt_steps < 1 or cfg.adapt_warmup < 1:
        raise ConfigError("--adapt-lr must be positive, --adapt-every, --adapt-steps and --adapt-warmup at least 1")
    if not 0.0 <= cfg.adapt_anchor <= 1.0:
        raise ConfigError(f"--adapt-anchor must be between 0 and 1, got {cfg.adapt_anchor}")


def online_adapter_for(predictor, cfg) -> OnlineAdapter:
    """The :class:`OnlineAdapter` of ``predict --adapt online --adapt-params --adapt-lr --adapt-every
    --adapt-steps``."""
    return OnlineAdapter(predictor, OnlineAdaptSettings(params=cfg.adapt_params, lr=cfg.adapt_lr,
                                                        every=cfg.adapt_every, steps=cfg.adapt_steps,
                                                        anchor=cfg.adapt_anchor, warmup=cfg.adapt_warmup,
                                                        base_check=cfg.adapt_base_check))
