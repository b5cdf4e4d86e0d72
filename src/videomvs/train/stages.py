"""Training stages: which modules learn, at which learning rate, how the hidden state is warped, for how long.

A run is a list of :class:`Stage` s executed in order; the global step counts through all of them, and every
stage starts with a fresh Adam optimiser over its trainable parameters (as the official scripts build a new one
per phase). Modules are grouped as in the paper (:data:`MODULE_GROUPS`):

* pair network — ``backbone_frozen`` (FPN, encoder, decoder; MnasNet frozen) for ``freeze_backbone_steps``, then
  ``all``;
* fusion network (supplementary) — ``cell_decoder`` (cell + decoder, the rest frozen), ``fpn_encoder`` (+ FPN +
  encoder), ``everything`` (all), these three warping the hidden state with ground-truth depth, and
  ``cell_finetune`` (only the cell, warping with the network's own detached predictions, lr 5e-5, starting from the
  best validated checkpoint of ``everything``).

Frozen modules have ``requires_grad = False`` and are kept in eval mode, so their BatchNorm statistics do not
change either (the official scripts left frozen modules in train mode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Literal

import torch
from torch import nn

from videomvs.train.config import FusionTrainConfig, PairTrainConfig

MODULE_GROUPS: tuple[str, ...] = ("feature_extractor", "feature_pyramid", "encoder", "cell", "decoder")
"""Parameter groups. ``cell`` is everything that is not in one of the other four (the recurrent cell and any
parameter an ablation adds to it)."""

_NAMED_GROUPS = ("feature_extractor", "feature_pyramid", "encoder", "decoder")


@dataclass(frozen=True)
class Stage:
    """One training stage.

    Attributes:
        name: shown in logs, checkpoints and TensorBoard tags.
        steps: number of optimiser steps.
        lr: Adam learning rate.
        trainable: module groups (:data:`MODULE_GROUPS`) that learn; the others are frozen.
        warp: fusion only: ``gt`` warps the hidden state with ground-truth depth, ``pred`` with the network's own
            detached previous prediction (the inference behaviour).
        init_from_best: at the start of the stage, load the best validated weights of stage ``init_from_best``.
    """

    name: str
    steps: int
    lr: float
    trainable: tuple[str, ...]
    warp: Literal["gt", "pred"] = "gt"
    init_from_best: str | None = None


def group_of(parameter_name: str) -> str:
    """The module group of a parameter or buffer name (``encoder.block0.down.0.weight`` → ``encoder``)."""
    head = parameter_name.split(".", 1)[0]
    return head if head in _NAMED_GROUPS else "cell"


def named_group_parameters(model: nn.Module, groups: tuple[str, ...]) -> Iterator[tuple[str, nn.Parameter]]:
    """(name, parameter) of ``model`` whose group is in ``groups``."""
    for name, param in model.named_parameters():
        if group_of(name) in groups:
            yield name, param


def pair_stages(cfg: PairTrainConfig) -> list[Stage]:
    """``backbone_frozen`` (if ``freeze_backbone_steps`` > 0) and ``all`` (the remaining steps)."""
    frozen = min(cfg.freeze_backbone_steps, cfg.steps)
    stages = []
    if frozen > 0:
        stages.append(Stage("backbone_frozen", frozen, cfg.lr, ("feature_pyramid", "encoder", "decoder")))
    if cfg.steps - frozen > 0:
        stages.append(Stage("all", cfg.steps - frozen, cfg.lr, MODULE_GROUPS))
    return stages


def fusion_stages(cfg: FusionTrainConfig) -> list[Stage]:
    """The supplementary's four stages (those named in ``cfg.stages``)."""
    all_stages = {
        "cell_decoder": Stage("cell_decoder", cfg.cell_decoder_steps, cfg.lr, ("cell", "decoder")),
        "fpn_encoder": Stage("fpn_encoder", cfg.fpn_encoder_steps, cfg.lr,
                             ("feature_pyramid", "encoder", "cell", "decoder")),
        "everything": Stage("everything", cfg.everything_steps, cfg.lr, MODULE_GROUPS),
        "cell_finetune": Stage("cell_finetune", cfg.cell_finetune_steps, cfg.finetune_lr, ("cell",), warp="pred",
                               init_from_best="everything" if cfg.finetune_from_best else None),
    }
    return [all_stages[name] for name in cfg.stages]


def stages_for(cfg: PairTrainConfig | FusionTrainConfig) -> list[Stage]:
    """The stages of a run."""
    return fusion_stages(cfg) if isinstance(cfg, FusionTrainConfig) else pair_stages(cfg)


def locate_step(stages: list[Stage], global_step: int) -> tuple[int, int]:
    """(stage index, steps already done in it) for ``global_step`` steps done; past the end → (len, 0)."""
    done = 0
    for k, stage in enumerate(stages):
        if global_step < done + stage.steps:
            return k, global_step - done
        done += stage.steps
    return len(stages), 0


def stage_start(stages: list[Stage], index: int) -> int:
    """Global step at which stage ``index`` starts."""
    return sum(s.steps for s in stages[:index])


def apply_stage(model: nn.Module, stage: Stage, *, freeze_bn: bool = False) -> list[nn.Parameter]:
    """Set ``requires_grad`` for ``stage`` and return the trainable parameters (in ``named_parameters`` order).

    With ``freeze_bn`` the BatchNorm affine parameters are frozen too (official ``freeze_batchnorm``).
    """
    bn_params = set()
    if freeze_bn:
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                bn_params.update(id(p) for p in module.parameters(recurse=False))
    trainable = []
    for name, param in model.named_parameters():
        on = group_of(name) in stage.trainable and id(param) not in bn_params
        param.requires_grad_(on)
        if on:
            trainable.append(param)
    return trainable


def set_train_mode(model: nn.Module, stage: Stage, *, freeze_bn: bool = False) -> None:
    """``model.train()``, then eval mode for the frozen groups (and for every BatchNorm with ``freeze_bn``)."""
    model.train()
    for name, child in model.named_children():
        if group_of(name) not in stage.trainable:
            child.eval()
    if freeze_bn:
        for module in model.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.eval()


def trainable_count(params: list[nn.Parameter]) -> int:
    """Number of scalar parameters in ``params``."""
    return int(sum(p.numel() for p in params))


def make_optimizer(params: list[nn.Parameter], stage: Stage, betas: tuple[float, float], weight_decay: float
                   ) -> torch.optim.Adam:
    """Adam over ``params`` at the stage's learning rate."""
    return torch.optim.Adam(params, lr=stage.lr, betas=tuple(betas), weight_decay=weight_decay)


def cosine_factor(t: float, min_factor: float) -> float:
    """Half-cosine decay from 1 at ``t = 0`` to ``min_factor`` at ``t = 1`` (``t`` clamped to [0, 1])."""
    t = min(max(t, 0.0), 1.0)
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * t))


def stage_lr(stage: Stage, step_in_stage: int, schedule: str = "constant", warmup_steps: int = 0,
             min_factor: float = 0.05) -> float:
    """Learning rate of the optimiser step that follows ``step_in_stage`` finished steps of ``stage``.

    ``constant``: ``stage.lr``. ``cosine``: linear warm-up from ``stage.lr / warmup_steps`` over ``warmup_steps``,
    then a half cosine (:func:`cosine_factor`) from ``stage.lr`` down to ``min_factor * stage.lr`` at the stage's
    last step.
    """
    if schedule == "constant":
        return stage.lr
    if schedule != "cosine":
        raise ValueError(f"unknown learning-rate schedule {schedule!r}")
    s = int(step_in_stage)
    warm = min(int(warmup_steps), max(stage.steps - 1, 0))
    if s < warm:
        return stage.lr * (s + 1) / warm
    span = max(stage.steps - 1 - warm, 1)
    return stage.lr * cosine_factor((s - warm) / span, min_factor)
