"""A minimal stand-in for the two torchvision pieces the OFFICIAL DeepVideoMVS models import, for
``bench_official.py`` only (not part of the package; nothing else imports it).

torchvision does not install beside the CPU build of torch the project uses, and the official ``dvmvs`` model files
import ``torchvision.models.mnasnet1_0`` and ``torchvision.ops.FeaturePyramidNetwork`` at module level.
:func:`install` puts a ``torchvision`` package with just those two on ``sys.modules`` (and empty ``pytorch3d``
placeholders when pytorch3d is missing: ``dvmvs/utils.py`` imports it at module level for a function the online
step never calls). Built from the project's own modules, which reproduce torchvision's layouts for weight import:

- ``models.mnasnet1_0(pretrained=...)`` returns a module whose ``.layers`` is an ``nn.Sequential`` of the 17
  children of torchvision's MnasNet-1.0 ``layers`` (stem conv/BN/ReLU, depthwise conv/BN/ReLU, 1×1 conv/BN, six
  inverted-residual stacks, the 1280-channel head conv/BN/ReLU), with the same layer types, channels, kernel
  sizes, strides and BatchNorm momentum: the project's :class:`~videomvs.models.mnasnet.MnasNetFeatures`
  flattened, its depthwise convolutions turned back into plain ``nn.Conv2d``. Weights are random (``pretrained``
  is ignored: no download; speed does not depend on values).
- ``ops.FeaturePyramidNetwork(in_channels_list, out_channels, extra_blocks=None)`` computes what torchvision's
  computes: an ``OrderedDict`` of levels in, 1×1 lateral convs, nearest up-sampling to the finer level's size,
  3×3 output convs on every level (the coarsest included), an ``OrderedDict`` with the same keys out. Its
  parameters are those of the project's :class:`~videomvs.models.fpn.FeaturePyramid` (torchvision 0.6 names,
  as in the official weight files).
"""

from __future__ import annotations

import importlib.util
import sys
import types
from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from videomvs.models.fpn import FeaturePyramid
from videomvs.models.mnasnet import BN_MOMENTUM, MnasNetFeatures

HEAD_CHANNELS = 1280
"""Channels of torchvision MnasNet's last 1×1 conv (children 14–16 of ``layers``; DeepVideoMVS uses 0–13)."""


def _plain_conv(conv: nn.Conv2d) -> nn.Conv2d:
    """An ``nn.Conv2d`` with ``conv``'s configuration and parameters (the project's ``DepthwiseConv2d`` subclass
    adds an autocast branch to ``forward``; torchvision's layers are plain ``nn.Conv2d``)."""
    plain = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
                      padding=conv.padding, dilation=conv.dilation, groups=conv.groups, bias=conv.bias is not None)
    plain.load_state_dict(conv.state_dict())
    return plain


def _plain_convs(module: nn.Module) -> nn.Module:
    """``module`` with every ``nn.Conv2d`` subclass instance below it replaced by a plain ``nn.Conv2d``."""
    for name, child in module.named_children():
        if isinstance(child, nn.Conv2d) and type(child) is not nn.Conv2d:
            setattr(module, name, _plain_conv(child))
        else:
            _plain_convs(child)
    return module


class MNASNet(nn.Module):
    """Holds ``layers``: torchvision MnasNet-1.0's feature ``nn.Sequential`` (17 children). No classifier."""

    def __init__(self) -> None:
        super().__init__()
        features = _plain_convs(MnasNetFeatures())
        children = list(features.layer1.children())  # 0–7: stem, depthwise separable conv
        for stage in (features.layer2, features.layer3, features.layer4, features.layer5):
            children += list(stage.children())  # 8–13: the six inverted-residual stacks
        last = MnasNetFeatures.out_channels[-1]
        children += [nn.Conv2d(last, HEAD_CHANNELS, 1, bias=False),  # 14–16: head
                     nn.BatchNorm2d(HEAD_CHANNELS, momentum=BN_MOMENTUM), nn.ReLU(inplace=True)]
        self.layers = nn.Sequential(*children)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The 1280-channel 1/32 feature map (``layers`` only)."""
        return self.layers(x)


def mnasnet1_0(pretrained: bool = False, **_: object) -> MNASNet:
    """torchvision's ``models.mnasnet1_0`` signature; random weights whatever ``pretrained`` says (no download)."""
    return MNASNet()


class FeaturePyramidNetwork(FeaturePyramid):
    """torchvision's ``ops.FeaturePyramidNetwork`` without norm layers or extra blocks (what DeepVideoMVS builds)."""

    def __init__(self, in_channels_list: list[int], out_channels: int, extra_blocks: object = None) -> None:
        if extra_blocks is not None:
            raise NotImplementedError("the torchvision stand-in has no extra_blocks (DeepVideoMVS passes None)")
        super().__init__(tuple(in_channels_list), out_channels)

    def forward(self, x: OrderedDict[str, torch.Tensor]) -> OrderedDict[str, torch.Tensor]:  # type: ignore[override]
        """Args: x, feature maps fine → coarse by name. Returns: the FPN output of every level, same names."""
        names, levels = list(x.keys()), list(x.values())
        last_inner = self.inner_blocks[-1](levels[-1])
        results = [self.layer_blocks[-1](last_inner)]
        for idx in range(len(levels) - 2, -1, -1):
            lateral = self.inner_blocks[idx](levels[idx])
            last_inner = lateral + F.interpolate(last_inner, size=lateral.shape[-2:], mode="nearest")
            results.insert(0, self.layer_blocks[idx](last_inner))
        return OrderedDict(zip(names, results))


def _package(name: str, **attributes: object) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__path__ = []  # a package, so that ``from name import sub`` works
    for key, value in attributes.items():
        setattr(module, key, value)
    return module


def install() -> None:
    """Put the ``torchvision`` stand-in (``models``, ``ops``) on ``sys.modules``, replacing any torchvision there,
    and empty ``pytorch3d`` / ``pytorch3d.structures`` / ``pytorch3d.renderer`` placeholders if pytorch3d is not
    importable. Call before importing the official ``dvmvs`` modules."""
    models = _package("torchvision.models", mnasnet1_0=mnasnet1_0, MNASNet=MNASNet)
    ops = _package("torchvision.ops", FeaturePyramidNetwork=FeaturePyramidNetwork)
    sys.modules.update({"torchvision": _package("torchvision", models=models, ops=ops, __version__="shim"),
                        "torchvision.models": models, "torchvision.ops": ops})
    if "pytorch3d" not in sys.modules and importlib.util.find_spec("pytorch3d") is None:
        structures, renderer = _package("pytorch3d.structures"), _package("pytorch3d.renderer")
        sys.modules.update({"pytorch3d": _package("pytorch3d", structures=structures, renderer=renderer),
                            "pytorch3d.structures": structures, "pytorch3d.renderer": renderer})
