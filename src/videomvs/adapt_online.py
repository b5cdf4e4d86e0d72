"""Online self-supervised adaptation: :class:`OnlineAdapter` (``videomvs predict --adapt online``).

A wrapper around :meth:`videomvs.online.OnlineDepthPredictor.step`. Each keyframe is predicted first with the
current weights; the weights are pulled part of the way back to the base weights (``anchor``); the keyframe is
scored with the base weights too, and when they do better the adapted weights are dropped (``base_check``, the
online mode's guard); otherwise one Adam step (learning rate warmed up over the first updates) is taken on the
self-supervised loss of that keyframe. With ``decoder-cell`` the keyframe is then decoded again with the updated
weights. A loss-spike guard restores the last weights that gave a healthy loss. The shared engine (parameter sets,
Adam, precision) is :mod:`videomvs.adapt`; ground truth is never read.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import statistics
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from videomvs import geometry
from videomvs.adapt import ParamSet, AmpMode, _adam, amp_dtype_for, select_parameters
from videomvs.errors import ConfigError
from videomvs.keyframes import KeyframeEvent
from videomvs.train.selfsup import SelfSupWeights, denormalize_image, identity_error, selfsup_loss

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
    max_drift: float = 0.0
    """With ``base_check``: also go back to the base weights when the keyframe's predicted depth has drifted from the
    base weights' prediction of it by more than this ``|log median(D / D_base)|`` (the offline guard's scale drift,
    free here: both predictions are made anyway); 0 = off."""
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
    drifts: int = 0
    """Of the ``resets``, those caused by the drift check (``max_drift``)."""
    seconds: float = 0.0
    losses: list[float] = field(default_factory=list)
    base_losses: list[float] = field(default_factory=list)
    """The base weights' loss of each checked keyframe (``base_check``)."""

    def to_dict(self) -> dict:
        return {"updates": self.updates, "restores": self.restores, "resets": self.resets, "rejected": self.rejected,
                "drifts": self.drifts,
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


def _scale_drift(inverse: torch.Tensor, base_inverse: torch.Tensor) -> float:
    """``|log median(D / D_base)|`` of two inverse-depth maps (``median(inv_base / inv)``)."""
    ratio = (base_inverse.float() / inverse.float().clamp(min=1e-8)).flatten()
    ratio = ratio[torch.isfinite(ratio) & (ratio > 0)]
    return abs(math.log(float(ratio.median()))) if ratio.numel() else math.inf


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
        self._last_inverse: torch.Tensor | None = None  # the finest inverse depth of the last scored sample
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
            self._last_inverse = inverse_depths[-1].detach()  # for the drift check
            return self._keyframe_loss(sample, inverse_depths)
        else:
            with self._hooks.convs():
                features = model.features(image)
                src_halves = [model.features(src)[0] for src in sample.src_images]
            inverse_depths = model.step(features, src_halves, pose, sample.src_poses, K, image, sample.state,
                                        hooks=self._hooks).depth.inverse_depths
        self._last_inverse = inverse_depths[-1].detach()  # for the drift check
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
        base_inverse = None
        if s.base_check:
            with torch.no_grad():
                base_value = float(self._sample_loss(sample, self._base_model))
            base_inverse = self._last_inverse
            self.stats.base_losses.append(base_value)
        loss = self._sample_loss(sample)
        value = float(loss.detach())  # the guard watches the current keyframe
        drifted = s.max_drift > 0 and base_inverse is not None and _scale_drift(
            self._last_inverse, base_inverse) > s.max_drift
        self.stats.drifts += int(drifted)
        if base_value is not None and math.isfinite(value) and (
                drifted or base_value < (1.0 - s.base_margin) * value):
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
    """``predict --adapt online`` / ``offline``: refuse the options they do not work with, before any output exists.

    Raises:
        ConfigError: with ``--backend onnxruntime`` (both modes); online: ``--keyframes`` (bulk mode), ``--dtype
            bfloat16``, a non-positive ``--adapt-lr`` or ``--adapt-every`` below 1.
    """
    if cfg.adapt not in ("off", "online", "offline"):
        raise ConfigError(f"--adapt must be off, online or offline, got {cfg.adapt!r}")
    if cfg.adapt == "offline":
        if getattr(cfg, "backend", "torch") != "torch":
            raise ConfigError("--adapt offline trains the PyTorch network: it needs --backend torch")
        return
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
