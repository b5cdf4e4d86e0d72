"""Feature pyramid network (Lin et al. 2017) with torchvision's ``FeaturePyramidNetwork`` semantics.

Lateral 1×1 convolutions (with bias) bring every level to ``out_channels``; going from coarse to fine, the running
top-down map is up-sampled with nearest interpolation to the next level's size and added to its lateral; a 3×3
convolution (with bias) then gives each level's output. DeepVideoMVS keeps the 1/2 … 1/16 outputs.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class FeaturePyramid(nn.Module):
    """FPN over the five backbone levels; returns the four finest outputs (1/2, 1/4, 1/8, 1/16)."""

    def __init__(self, in_channels: Sequence[int] = (16, 24, 40, 96, 320), out_channels: int = 32) -> None:
        super().__init__()
        self.inner_blocks = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        # The coarsest output conv exists in the official weights but its output is never used.
        self.layer_blocks = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        self.out_channels = out_channels

    def forward(self, levels: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Args: levels, the five backbone maps fine → coarse.
        Returns: (half, quarter, one_eight, one_sixteen), each (B, out_channels, h, w)."""
        if len(levels) != len(self.inner_blocks):
            raise ValueError(f"expected {len(self.inner_blocks)} levels, got {len(levels)}")
        last = self.inner_blocks[-1](levels[-1])
        outputs: list[torch.Tensor] = []
        for idx in range(len(levels) - 2, -1, -1):
            lateral = self.inner_blocks[idx](levels[idx])
            last = lateral + F.interpolate(last, size=lateral.shape[-2:], mode="nearest")
            outputs.insert(0, self.layer_blocks[idx](last))
        return outputs[0], outputs[1], outputs[2], outputs[3]
