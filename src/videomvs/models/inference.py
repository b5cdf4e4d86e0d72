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


def geometry_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype of poses, intrinsics and the recurrent state for a network running in ``dtype``."""
    return torch.float32 if dtype in REDUCED else dtype


def load_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype to load weights in before :func:`for_inference` (float32 for reduced precisions: BatchNorm folding
    needs the full-precision statistics)."""
    return torch.float32 if dtype in REDUCED else dtype


def bf16_supported() -> bool:
    """True when this CPU has native bfloat16 matrix/dot-product instructions (AMX-BF16 or AVX512-BF16)."""
    try:
        flags = open("/proc/cpuinfo", encoding="ascii", errors="replace").read()
    except OSError:
        return False
    return " amx_bf16" in flags or " avx512_bf16" in flags


class _Float32Head(nn.Module):
    """A depth head (convolution + sigmoid) kept in float32 inside a reduced-precision network."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head.float()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(x.float())


class PrepackedConv2d(nn.Module):
    """A reduced-precision ``Conv2d`` that also keeps its weight pre-packed in oneDNN's blocked layout.

    A plain channels-last bfloat16 convolution reorders its weight into oneDNN's blocked layout on every call; for
    the convolutions at the coarse levels (the ConvLSTM's 3×3 1024 → 2048 gate convolution has 19 M weights for 80
    output pixels) that reorder is most of the time (measured: 23.7 ms plain, 3.1 ms pre-packed). The pre-packed
    path is taken when the weight has more elements than the output, else the plain one (cheaper layout
    conversions). Same weights, same values up to the summation order.
    """

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        self.plain = conv
        dtype = conv.weight.dtype
        with torch.no_grad():
            self.packed_weight = torch._C._nn.mkldnn_reorder_conv2d_weight(
                conv.weight.detach().float().contiguous().to_mkldnn(dtype), list(conv.padding), list(conv.stride),
                list(conv.dilation), conv.groups)
            bias = conv.bias.detach().float() if conv.bias is not None else conv.weight.new_zeros(
                conv.out_channels, dtype=torch.float32)
            self.packed_bias = bias.to_mkldnn()  # float32 bias, as torch.utils.mkldnn keeps it for accuracy

    @property
    def weight(self) -> torch.Tensor:
        return self.plain.weight

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.plain
        out_pixels = p.out_channels * (x.shape[-2] // p.stride[0]) * (x.shape[-1] // p.stride[1]) * x.shape[0]
        if x.device.type != "cpu" or p.weight.numel() < out_pixels:
            return p(x)
        y = torch.mkldnn_convolution(x.to(p.weight.dtype).to_mkldnn(), self.packed_weight, self.packed_bias,
                                     list(p.padding), list(p.stride), list(p.dilation), p.groups)
        return y.to_dense().contiguous(memory_format=torch.channels_last)


def _prepack_convs(module: nn.Module) -> int:
    """Wrap every ungrouped ``Conv2d`` of ``module`` (in place) in :class:`PrepackedConv2d`; returns the count."""
    count = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, nn.Conv2d) and child.groups == 1 and child.weight.numel() >= 65536:
                setattr(parent, name, PrepackedConv2d(child))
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
    copy with BatchNorms folded (in float32), convolutions cast and in ``channels_last`` (on the CPU the large ones
    also pre-packed, :class:`PrepackedConv2d`), depth heads in float32; the state-dict keys of the copy differ (it
    is for inference only, never saved).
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
    if prepared_on_cpu(prepared):
        _prepack_convs(prepared)
    for name, head in heads.items():
        setattr(decoder, name, _Float32Head(head.to(memory_format=torch.channels_last)))
    prepared.inference_dtype = dtype  # type: ignore[attr-defined]
    return prepared.eval()
