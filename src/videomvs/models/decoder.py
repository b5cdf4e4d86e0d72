"""Cost-volume decoder: multi-scale sigmoid inverse-depth heads and a full-resolution refinement block."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from videomvs.models.blocks import cat_channels, conv_bn_relu, depth_head, upsample2x


@dataclass
class DepthOutput:
    """Decoder outputs, finest last. Depths in metres, (B, 1, h, w) each.

    ``sigmoids[i]`` is the raw head output, ``inverse_depths[i] = 1/max + (1/min − 1/max)·sigmoid`` and
    ``depths[i] = 1 / inverse_depths[i]``, for scales 1/16, 1/8, 1/4, 1/2 and full resolution.
    """

    sigmoids: list[torch.Tensor]
    inverse_depths: list[torch.Tensor]
    depths: list[torch.Tensor]

    @property
    def depth_full(self) -> torch.Tensor:
        """(B, 1, H, W) full-resolution depth, the prediction."""
        return self.depths[-1]


class DecoderBlock(nn.Module):
    """×2 bilinear up-sampling + conv, concatenation with the skip (and the up-sampled coarser sigmoid), 2 convs."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, with_depth: bool) -> None:
        super().__init__()
        self.up_conv = conv_bn_relu(in_ch, out_ch, kernel_size)
        # skip has out_ch channels, so [up, skip] has in_ch = 2·out_ch, plus one for the depth
        self.conv1 = conv_bn_relu(in_ch + (1 if with_depth else 0), out_ch, kernel_size)
        self.conv2 = conv_bn_relu(out_ch, out_ch, kernel_size)

    def forward(self, x: torch.Tensor, skip: torch.Tensor, sigmoid_depth: torch.Tensor | None) -> torch.Tensor:
        x = self.up_conv(upsample2x(x))
        parts = [x, skip] if sigmoid_depth is None else [x, skip, upsample2x(sigmoid_depth).to(x.dtype)]
        return self.conv2(self.conv1(cat_channels(parts)))


class CostVolumeDecoder(nn.Module):
    """Decodes the bottleneck (or the ConvLSTM hidden state) into depth at five scales.

    Args:
        hyper_channels: width h (the bottleneck has 16h channels).
        min_depth, max_depth: range of the sigmoid → inverse-depth mapping, metres.
    """

    def __init__(self, hyper_channels: int = 32, min_depth: float = 0.25, max_depth: float = 20.0) -> None:
        super().__init__()
        h = hyper_channels
        self.inverse_depth_base = 1.0 / max_depth
        self.inverse_depth_multiplier = 1.0 / min_depth - 1.0 / max_depth
        self.block1 = DecoderBlock(16 * h, 8 * h, 3, with_depth=False)
        self.block2 = DecoderBlock(8 * h, 4 * h, 3, with_depth=True)
        self.block3 = DecoderBlock(4 * h, 2 * h, 3, with_depth=True)
        self.block4 = DecoderBlock(2 * h, h, 5, with_depth=True)
        self.refine = nn.Sequential(conv_bn_relu(h + 4, h, 5), conv_bn_relu(h, h, 5))
        self.head_one_sixteen = depth_head(8 * h)
        self.head_one_eight = depth_head(4 * h)
        self.head_quarter = depth_head(2 * h)
        self.head_half = depth_head(h)
        self.head_full = depth_head(h)

    def forward(
        self, image_b3hw: torch.Tensor, skips: list[torch.Tensor], bottom: torch.Tensor
    ) -> DepthOutput:
        """Args: normalised reference image (B, 3, H, W); encoder skips (1/2 … 1/16); bottom (B, 16h, H/32, W/32)."""
        skip0, skip1, skip2, skip3 = skips
        x1 = self.block1(bottom, skip3, None)
        s16 = self.head_one_sixteen(x1)
        x2 = self.block2(x1, skip2, s16)
        s8 = self.head_one_eight(x2)
        x3 = self.block3(x2, skip1, s8)
        s4 = self.head_quarter(x3)
        x4 = self.block4(x3, skip0, s4)
        s2 = self.head_half(x4)
        up = [upsample2x(x4), upsample2x(s2).to(x4.dtype), image_b3hw.to(x4.dtype)]
        refined = self.refine(cat_channels(up))
        s1 = self.head_full(refined)
        sigmoids = [s16, s8, s4, s2, s1]
        inverse = [self.inverse_depth_multiplier * s + self.inverse_depth_base for s in sigmoids]
        depths = [1.0 / inv for inv in inverse]
        return DepthOutput(sigmoids=sigmoids, inverse_depths=inverse, depths=depths)
