"""MnasNet-1.0 feature layers (Tan et al. 2019), implemented here because torchvision does not install beside the
CPU build of torch used by the project.

The module tree reproduces torchvision's ``mnasnet1_0().layers`` split at the points DeepVideoMVS uses, so the
official (and torchvision ImageNet) weights load onto it key for key:

=========  ==============================  ===========  ========
name       torchvision ``layers`` indices  resolution   channels
=========  ==============================  ===========  ========
layer1     0 … 7                           1/2          16
layer2     8                               1/4          24
layer3     9                               1/8          40
layer4     10 … 11                         1/16         96
layer5     12 … 13                         1/32         320
=========  ==============================  ===========  ========
"""

from __future__ import annotations

import torch
from torch import nn

# torchvision uses the TensorFlow default momentum for MnasNet's BatchNorms
BN_MOMENTUM = 1 - 0.9997


class DepthwiseConv2d(nn.Conv2d):
    """A depthwise ``Conv2d`` that runs in float32 under CPU autocast.

    oneDNN's bfloat16 depthwise convolution is slower than float32 on the CPUs measured here, backward above all
    (a 5×5 depthwise layer of 1152 channels at 4×4, batch 16, forward + backward: 7.2 ms float32 channels-last,
    22.7 ms bfloat16), while the 1×1 convolutions around it gain from bfloat16. Same parameters and state-dict keys
    as ``nn.Conv2d``; outside CPU autocast it is exactly ``nn.Conv2d``.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.device.type == "cpu" and torch.is_autocast_enabled("cpu"):
            with torch.autocast("cpu", enabled=False):
                return super().forward(x.float())
        return super().forward(x)


class InvertedResidual(nn.Module):
    """MobileNetV2 inverted residual: 1×1 expand → k×k depthwise (stride) → 1×1 project, skip when shapes match."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, stride: int, expansion: int,
                 bn_momentum: float = BN_MOMENTUM) -> None:
        super().__init__()
        if stride not in (1, 2) or kernel_size not in (3, 5):
            raise ValueError(f"unsupported stride {stride} / kernel {kernel_size}")
        mid = in_ch * expansion
        self.apply_residual = in_ch == out_ch and stride == 1
        self.layers = nn.Sequential(
            nn.Conv2d(in_ch, mid, 1, bias=False),
            nn.BatchNorm2d(mid, momentum=bn_momentum),
            nn.ReLU(inplace=True),
            DepthwiseConv2d(mid, mid, kernel_size, padding=kernel_size // 2, stride=stride, groups=mid, bias=False),
            nn.BatchNorm2d(mid, momentum=bn_momentum),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch, momentum=bn_momentum),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.layers(x)
        return y + x if self.apply_residual else y


def _stack(in_ch: int, out_ch: int, kernel_size: int, stride: int, expansion: int, repeats: int) -> nn.Sequential:
    blocks = [InvertedResidual(in_ch, out_ch, kernel_size, stride, expansion)]
    blocks += [InvertedResidual(out_ch, out_ch, kernel_size, 1, expansion) for _ in range(repeats - 1)]
    return nn.Sequential(*blocks)


class MnasNetFeatures(nn.Module):
    """MnasNet-1.0 up to 1/32 resolution, returning the five feature maps (1/2 … 1/32)."""

    out_channels = (16, 24, 40, 96, 320)

    def __init__(self) -> None:
        super().__init__()
        m = BN_MOMENTUM
        self.layer1 = nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1, stride=2, bias=False),
            nn.BatchNorm2d(32, momentum=m),
            nn.ReLU(inplace=True),
            DepthwiseConv2d(32, 32, 3, padding=1, stride=1, groups=32, bias=False),
            nn.BatchNorm2d(32, momentum=m),
            nn.ReLU(inplace=True),
            nn.Conv2d(32, 16, 1, bias=False),
            nn.BatchNorm2d(16, momentum=m),
        )
        self.layer2 = nn.Sequential(_stack(16, 24, 3, 2, 3, 3))
        self.layer3 = nn.Sequential(_stack(24, 40, 5, 2, 3, 3))
        self.layer4 = nn.Sequential(_stack(40, 80, 5, 2, 6, 3), _stack(80, 96, 3, 1, 6, 2))
        self.layer5 = nn.Sequential(_stack(96, 192, 5, 2, 6, 4), _stack(192, 320, 3, 1, 6, 1))

    def forward(self, image_b3hw: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Args: image_b3hw (B, 3, H, W), normalised RGB, H and W divisible by 32.
        Returns: five maps (B, C_i, H/2^i, W/2^i) for i = 1 … 5."""
        x1 = self.layer1(image_b3hw)
        x2 = self.layer2(x1)
        x3 = self.layer3(x2)
        x4 = self.layer4(x3)
        x5 = self.layer5(x4)
        return x1, x2, x3, x4, x5
