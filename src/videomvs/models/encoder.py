"""Cost-volume encoder: a U-Net encoder over the cost volume with FPN features injected at every level."""

from __future__ import annotations

import torch
from torch import nn

from videomvs.models.blocks import cat_channels, conv_bn_relu


class EncoderBlock(nn.Module):
    """Stride-2 conv, then two stride-1 convs (all conv → BN → ReLU)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int) -> None:
        super().__init__()
        self.down = conv_bn_relu(in_ch, out_ch, kernel_size, stride=2)
        self.conv1 = conv_bn_relu(out_ch, out_ch, kernel_size)
        self.conv2 = conv_bn_relu(out_ch, out_ch, kernel_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(self.conv1(self.down(x)))


class CostVolumeEncoder(nn.Module):
    """Aggregates [features, cost volume] at 1/2 and descends to the 1/32 bottleneck.

    Args:
        n_planes: depth planes D of the cost volume.
        fpn_channels: FPN feature channels.
        hyper_channels: width h; levels have h, 2h, 4h, 8h and the bottleneck 16h channels.
    """

    def __init__(self, n_planes: int = 64, fpn_channels: int = 32, hyper_channels: int = 32) -> None:
        super().__init__()
        h = hyper_channels
        self.aggregator0 = conv_bn_relu(n_planes + fpn_channels, h, 5)
        self.block0 = EncoderBlock(h, 2 * h, 5)
        self.aggregator1 = conv_bn_relu(2 * h + fpn_channels, 2 * h, 3)
        self.block1 = EncoderBlock(2 * h, 4 * h, 3)
        self.aggregator2 = conv_bn_relu(4 * h + fpn_channels, 4 * h, 3)
        self.block2 = EncoderBlock(4 * h, 8 * h, 3)
        self.aggregator3 = conv_bn_relu(8 * h + fpn_channels, 8 * h, 3)
        self.block3 = EncoderBlock(8 * h, 16 * h, 3)

    def forward(
        self,
        features: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
        cost_volume_bdhw: torch.Tensor,
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Args: features (half, quarter, one_eight, one_sixteen) of the reference image; cost volume at 1/2.
        Returns: (skips at 1/2, 1/4, 1/8, 1/16; bottleneck (B, 16h, H/32, W/32))."""
        half, quarter, one_eight, one_sixteen = features
        skip0 = self.aggregator0(cat_channels([half, cost_volume_bdhw]))
        out0 = self.block0(skip0)
        skip1 = self.aggregator1(cat_channels([quarter, out0]))
        out1 = self.block1(skip1)
        skip2 = self.aggregator2(cat_channels([one_eight, out1]))
        out2 = self.block2(skip2)
        skip3 = self.aggregator3(cat_channels([one_sixteen, out2]))
        bottleneck = self.block3(skip3)
        return [skip0, skip1, skip2, skip3], bottleneck
