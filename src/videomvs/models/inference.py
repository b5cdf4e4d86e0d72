"""Inference precision: the one name → dtype map, and a network prepared for fast bfloat16 inference on the CPU.

``float32`` and ``float64`` run the networks as they are (the conformance path). ``bfloat16`` runs every
convolution with bfloat16 weights and activations in ``channels_last`` layout (AMX / AVX512-BF16 units on current
Intel Xeons, many times faster than float32): BatchNorms are folded into their convolutions in float32 before the
cast; the depth heads (a 3×3 convolution to one channel + sigmoid, cheap) stay in float32 so that the depth keeps
float32 resolution; the geometry — poses, intrinsics, cost-volume sample positions, the z-buffered depth
hypothesis, the hidden-state warp — and the recurrent state (gates, layer norms, hidden and cell) run in float32
(see :meth:`videomvs.models.PairNet.step`).
"""

from __future__ import annotations

import copy
from typing import Literal

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

DtypeName = Literal["float32", "float64", "bfloat16"]
DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "float64": torch.float64, "bfloat16": torch.bfloat16}
"""Network precisions by name (``--dtype``)."""
REDUCED = (torch.bfloat16, torch.float16)


def torch_dtype(name: str) -> torch.dtype:
    """``"float32"`` / ``"float64"`` / ``"bfloat16"`` → the torch dtype (ValueError otherwise)."""
    try:
        return DTYPES[name]
    except KeyError:
        raise ValueError(f"unknown dtype {name!r} (expected one of {', '.join(DTYPES)})") from None


def full_dtype(dtype: torch.dtype) -> torch.dtype:
    """The full precision that goes with a network running in ``dtype``: float32 for bfloat16/float16, else
    ``dtype`` itself. Poses, intrinsics and the recurrent state use it, and weights are loaded in it before
    :func:`for_inference` (BatchNorm folding needs the full-precision statistics)."""
    return torch.float32 if dtype in REDUCED else dtype


def bf16_supported() -> bool:
    """True when this CPU has native bfloat16 matrix/dot-product instructions (AMX-BF16 or AVX512-BF16)."""
    try:
        flags = open("/proc/cpuinfo", encoding="ascii", errors="replace").read()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


class _Float32Head(nn.Module):
    """A depth head (3×3 convolution to one channel + sigmoid) kept in float32 inside a reduced-precision network.

    The convolution is computed exactly as a per-pixel matrix product with the nine taps' weights followed by a
    shifted sum of the nine tap maps (zero padding): oneDNN is slow for a one-channel float32 output (measured
    3.9 ms at 320×256 against 1.2 ms for the tap form)."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head.float()
        conv = self.head[0]
        self.tap_form = (isinstance(conv, nn.Conv2d) and conv.out_channels == 1 and conv.kernel_size == (3, 3)
                         and conv.padding == (1, 1) and conv.stride == (1, 1) and conv.dilation == (1, 1)
                         and conv.groups == 1)
        if self.tap_form:  # (C, 9): column ky·3 + kx holds weight[0, :, ky, kx]
            self.register_buffer("taps", conv.weight.detach()[0].permute(1, 2, 0).reshape(9, -1).t().contiguous(),
                                 persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.tap_form:
            return self.head(x.float())
        conv = self.head[0]
        height, width = x.shape[-2:]
        taps = torch.matmul(x.permute(0, 2, 3, 1).float(), self.taps)  # (B, H, W, 9)
        taps = torch.nn.functional.pad(taps.permute(0, 3, 1, 2), (1, 1, 1, 1))
        out = taps[:, 0:1, 0:height, 0:width].clone()
        for t in range(1, 9):
            ky, kx = divmod(t, 3)
            out += taps[:, t:t + 1, ky:ky + height, kx:kx + width]
        if conv.bias is not None:
            out += conv.bias.view(1, 1, 1, 1)
        return self.head[1:](out)


class FusedConv2d(nn.Module):
    """A reduced-precision ``Conv2d`` (optionally followed by ReLU) run as one oneDNN call with a pre-packed weight.

    A plain channels-last bfloat16 convolution reorders its weight into oneDNN's blocked layout on every call and
    the ReLU is a second pass over the output; at the coarse levels the reorder is most of the time (the ConvLSTM's
    3×3 1024 → 2048 gate convolution: 23.7 ms plain, 3.1 ms pre-packed), at full resolution the ReLU pass is
    (measured: conv + ReLU 25 ms, fused 8–11 ms, under load). The weight is packed once per input shape
    (``torch.ops.mkldnn._reorder_convolution_weight``), the convolution and ReLU run in
    ``torch.ops.mkldnn._convolution_pointwise`` (the kernels torch's inductor uses on the CPU). Same values as
    ``relu(conv(x))``, including the input padding that a convolution's own ``pad_input`` adds
    (EfficientNet-Lite0's "same" padding). Falls back to the plain module off the CPU.
    """

    def __init__(self, conv: nn.Conv2d, relu: bool) -> None:
        super().__init__()
        self.plain = conv
        self.relu = relu
        self._packed: dict[tuple[int, ...], torch.Tensor] = {}

    @property
    def weight(self) -> torch.Tensor:
        return self.plain.weight

    def extra_repr(self) -> str:
        return f"relu={self.relu}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.plain
        if x.device.type != "cpu" or isinstance(p.padding, str):
            y = p(x)
            return torch.relu(y) if self.relu else y
        pad = getattr(p, "pad_input", None)  # EfficientNet's TensorFlow-"same" convolutions pad in their forward
        if pad is not None:
            x = pad(x)
        key = tuple(x.shape)
        packed = self._packed.get(key)
        if packed is None:
            packed = torch.ops.mkldnn._reorder_convolution_weight(
                p.weight, list(p.padding), list(p.stride), list(p.dilation), p.groups, list(key))
            self._packed[key] = packed
        x = x.to(p.weight.dtype).contiguous(memory_format=torch.channels_last)
        return torch.ops.mkldnn._convolution_pointwise(
            x, packed, p.bias, list(p.padding), list(p.stride), list(p.dilation), p.groups,
            "relu" if self.relu else "none", [], "")


def fuse_convolutions(module: nn.Module) -> int:
    """Replace every ``Conv2d`` of ``module`` by :class:`FusedConv2d` (in place), taking in a ReLU that follows it
    inside an ``nn.Sequential`` (``nn.Identity`` between them, e.g. a folded BatchNorm, is skipped); returns the
    number of convolutions replaced."""
    count = 0
    for parent in list(module.modules()):
        if isinstance(parent, FusedConv2d):
            continue
        names = list(parent._modules)
        for i, name in enumerate(names):
            child = parent._modules[name]
            if not isinstance(child, nn.Conv2d):
                continue
            relu_name = None
            if isinstance(parent, nn.Sequential):
                j = i + 1
                while j < len(names) and isinstance(parent._modules[names[j]], nn.Identity):
                    j += 1
                if j < len(names) and isinstance(parent._modules[names[j]], nn.ReLU):
                    relu_name = names[j]
            parent._modules[name] = FusedConv2d(child, relu=relu_name is not None)
            if relu_name is not None:
                parent._modules[relu_name] = nn.Identity()
            count += 1
    return count


def fold_batchnorms(module: nn.Module) -> int:
    """Fold every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` inside an ``nn.Sequential`` into that
    convolution (the BatchNorm becomes ``nn.Identity``), in place. Returns the number folded."""
    folded = 0
    for seq in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for first, second in zip(names, names[1:]):
            conv, bn = seq._modules[first], seq._modules[second]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
                seq._modules[first] = fuse_conv_bn_eval(conv.eval(), bn.eval())
                seq._modules[second] = nn.Identity()
                folded += 1
    return folded


def prepared_on_cpu(model: nn.Module) -> bool:
    """True when the model's parameters are on the CPU (where oneDNN pre-packing applies)."""
    first = next(model.parameters(), None)
    return first is not None and first.device.type == "cpu"


def for_inference(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    """The network ready to run in ``dtype`` (eval mode).

    float32 / float64: the model itself, cast (no copy when it already has that dtype). bfloat16 / float16: a
    copy with BatchNorms folded (in float32), convolutions cast and in ``channels_last`` (on the CPU fused with their
    ReLU and run with pre-packed weights, :class:`FusedConv2d`), depth heads in float32; the state-dict keys of the
    copy differ (it is for inference only, never saved).
    """
    model = model.eval()
    if dtype not in REDUCED:
        return model.to(dtype)
    prepared = copy.deepcopy(model).float().eval()
    fold_batchnorms(prepared)
    decoder = getattr(prepared, "decoder", None)
    heads = {n: c for n, c in decoder.named_children() if n.startswith("head_")} if decoder is not None else {}
    for name in heads:  # detached while the rest is cast, so their weights are never rounded
        setattr(decoder, name, nn.Identity())
    prepared = prepared.to(dtype).to(memory_format=torch.channels_last)
    if prepared_on_cpu(prepared) and torch.backends.mkldnn.is_available():
        fuse_convolutions(prepared)
    for name, head in heads.items():
        setattr(decoder, name, _Float32Head(head.to(memory_format=torch.channels_last)))
    return prepared.eval()
