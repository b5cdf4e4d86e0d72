"""Re-estimating BatchNorm statistics after (or during) training.

MnasNet's BatchNorms use torchvision's momentum of 0.0003 (the TensorFlow default), made for fine-tuning from
ImageNet statistics. When MnasNet starts from random weights, its running statistics then lag thousands of steps
behind the weights: in eval mode (validation, prediction, and frozen modules during training) the features are
computed with statistics of a much earlier network. With ``mnasnet`` trained from scratch for ~2000 steps, the cost
volume's matching cross-entropy was 3.7 in eval mode against 2.6–2.8 with batch statistics.

:func:`recalibrate_batchnorm` replaces every BatchNorm's running mean and variance by their exact average over a
set of training batches (``momentum=None``), without gradients and without touching any weight.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn


def batchnorm_modules(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm module of ``model`` that tracks running statistics."""
    return [m for m in model.modules()
            if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, forward: Callable[[Any], Any], batches: Iterable[Any]) -> int:
    """Set every BatchNorm's running statistics to their average over ``batches``.

    Each BatchNorm is reset, switched to a cumulative average (``momentum=None``) and to train mode (so it
    normalises with, and accumulates, batch statistics); ``forward(batch)`` is called for every batch without
    gradients; then the momenta and every module's train/eval mode are restored.

    Args:
        model: the network whose BatchNorms are re-estimated.
        forward: runs ``model`` on one batch (e.g. a training objective).
        batches: the batches (training data; their number is the sample size of the estimate).
    Returns:
        The number of batches used (0 leaves the statistics as they were).
    """
    norms = batchnorm_modules(model)
    modes = {m: m.training for m in model.modules()}
    saved = {m: (m.momentum, m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
             for m in norms}
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
        m.train()
    count = 0
    try:
        for batch in batches:
            forward(batch)
            count += 1
    finally:
        for m in norms:
            momentum, mean, var, tracked = saved[m]
            m.momentum = momentum
            if count == 0:
                m.running_mean.copy_(mean)
                m.running_var.copy_(var)
                m.num_batches_tracked.copy_(tracked)
        for m, mode in modes.items():
            m.train(mode)
    return count
