"""Convolution building blocks shared by the encoder and decoder (conv → BatchNorm → ReLU, 'same' padding)."""

from __future__ import annotations

import torch
from torch import nn
import torch.nn.functional as F


def conv_bn_relu(in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    """``Conv2d(bias=False, padding=(k−1)//2) → BatchNorm2d → ReLU``; state-dict keys ``0.weight``, ``1.*``."""
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=(kernel_size - 1) // 2, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def depth_head(in_channels: int) -> nn.Sequential:
    """3×3 convolution to one channel (with bias) followed by a sigmoid; key ``0.weight``/``0.bias``."""
    return nn.Sequential(nn.Conv2d(in_channels, 1, 3, padding=1), nn.Sigmoid())


def upsample2x(x: torch.Tensor) -> torch.Tensor:
    """Bilinear ×2 up-sampling with ``align_corners=True`` (as the official decoder)."""
    return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


def is_channels_last(t: torch.Tensor) -> bool:
    """True when ``t`` is laid out channels-last and not also plain contiguous (C = 1 or 1×1 maps are both)."""
    return t.is_contiguous(memory_format=torch.channels_last) and not t.is_contiguous()


def cat_channels(tensors: list[torch.Tensor]) -> torch.Tensor:
    """``torch.cat(tensors, dim=1)`` of (B, C_i, H, W) maps; channels-last inputs are concatenated as (B·H·W, C_i)
    matrices along their columns (same values; torch's channel-dimension cat takes a slow strided path: 3.1 ms
    instead of 0.7 ms for a 32 + 1 + 3-channel bfloat16 map at 320×256 on an AMX Xeon, and for float32 on an AVX2
    EPYC, one thread, 3.6 ms as an NHWC cat along the last dimension against 1.0 ms as matrices)."""
    if any(is_channels_last(t) for t in tensors) and all(t.is_contiguous(memory_format=torch.channels_last)
                                                           for t in tensors):
        b, _, h, w = tensors[0].shape
        rows = torch.cat([t.permute(0, 2, 3, 1).reshape(b * h * w, t.shape[1]) for t in tensors], dim=1)
        return rows.view(b, h, w, rows.shape[1]).permute(0, 3, 1, 2)
    return torch.cat(tensors, dim=1)
