"""Inference precision: the names of ``--dtype`` and what they resolve to, and a network prepared for fast
inference on the CPU.

Precisions (``--dtype``; :func:`resolve_precision`):

- ``auto`` (the default): ``bfloat16`` on a CPU with native bfloat16 (AMX-BF16 / AVX512-BF16,
  :func:`videomvs.cpu.bf16_supported`), else ``float32``; ``float32`` on CUDA.
- ``float32``: the network *prepared* (:func:`for_inference`): every BatchNorm folded into its convolution, the
  activation that follows (ReLU, ReLU6) fused into it, weights pre-packed once for oneDNN, ``channels_last`` end to
  end. Same function as the plain network up to float32 rounding (within the conformance tolerances).
- ``float32-exact``: the network as it is, float32 (the unprepared path, bit for bit what the conformance suite
  was recorded against; online adaptation trains it in place).
- ``float64``: the network as it is, float64.
- ``bfloat16``: prepared as ``float32``, with bfloat16 weights and activations. The depth heads (a 3×3 convolution to
  one channel + sigmoid, cheap) stay in float32 so that the depth keeps float32 resolution; the geometry — poses,
  intrinsics, cost-volume sample positions, the z-buffered depth hypothesis, the hidden-state warp — and the
  recurrent state (gates, layer norms, hidden and cell) run in float32 (see :meth:`videomvs.models.PairNet.step`).
  On a CPU without native bfloat16 it is emulated: correct, several times slower than float32, and said once in
  a warning; where oneDNN cannot pre-pack bfloat16 weights (AVX2-only CPUs) the convolutions run unpacked.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from videomvs import cpu

DtypeName = Literal["auto", "float32", "float32-exact", "float64", "bfloat16"]
DTYPE_NAMES: tuple[str, ...] = ("auto", "float32", "float32-exact", "float64", "bfloat16")
"""The ``--dtype`` choices, in help order."""
DTYPES: dict[str, torch.dtype] = {"float32": torch.float32, "float32-exact": torch.float32, "float64": torch.float64,
                                  "bfloat16": torch.bfloat16}
"""Network precisions by resolved name."""
REDUCED = (torch.bfloat16, torch.float16)
AUTO_HELP = ("auto = bfloat16 on CPUs with AMX-BF16/AVX512-BF16, float32 elsewhere (AVX2-only CPUs, CUDA); "
             "float32 = BatchNorms folded, activations fused, weights pre-packed, channels_last (conformant to float32 "
             "rounding); float32-exact = the network as it is; bfloat16 on a CPU without native bf16 runs emulated "
             "(slow, with a warning)")
"""What ``--dtype`` means, for the commands' help."""


@dataclass(frozen=True)
class Precision:
    """A resolved ``--dtype``.

    Attributes:
        name: ``float32``, ``float32-exact``, ``float64`` or ``bfloat16`` (never ``auto``).
        dtype: the network's torch dtype.
        prepared: run the copy prepared by :func:`for_inference` (folded, fused, packed, channels_last).
        reason: why this precision, one line (what ``auto`` saw, or "requested").
        warning: a line to show the user once (bfloat16 without native support), else None.
    """

    name: str
    dtype: torch.dtype
    prepared: bool
    reason: str
    warning: str | None = None


def resolve_precision(name: str | torch.dtype, device: str | torch.device = "cpu") -> Precision:
    """Resolve a ``--dtype`` name (or a torch dtype: float32 → ``float32``, the prepared path) on ``device``.

    Args:
        name: one of :data:`DTYPE_NAMES`, or ``torch.float32`` / ``torch.float64`` / ``torch.bfloat16``.
        device: where the network runs (``auto`` picks float32 on CUDA).
    Returns:
        The :class:`Precision`; ``auto`` asks :func:`videomvs.cpu.cpu_capabilities` (once per process).
    Raises:
        ValueError: an unknown name or dtype.
    """
    if isinstance(name, torch.dtype):
        names = {d: n for n, d in DTYPES.items() if n != "float32-exact"}
        if name not in names:
            raise ValueError(f"unsupported network dtype {name} (expected float32, float64 or bfloat16)")
        name = names[name]
    if name not in DTYPE_NAMES:
        raise ValueError(f"unknown dtype {name!r} (expected one of {', '.join(DTYPE_NAMES)})")
    on_cpu = torch.device(device).type == "cpu"
    caps = cpu.cpu_capabilities()
    reason, warning = "requested", None
    if name == "auto":
        if not on_cpu:
            name, reason = "float32", f"auto on {torch.device(device).type}: float32"
        elif caps.native_bf16:
            name, reason = "bfloat16", f"auto: this CPU has native bf16 ({caps.kind}: {caps.model_name})"
        else:
            name, reason = "float32", (f"auto: this CPU has no native bf16 ({caps.missing_bf16()} missing: "
                                       f"{caps.model_name}, {caps.kind}), float32 is its fast path")
    elif name == "bfloat16" and on_cpu and not caps.native_bf16:
        warning = (f"warning: --dtype bfloat16 on a CPU without native bf16 ({caps.missing_bf16()} missing: "
                   f"{caps.model_name}) runs emulated, several times slower than float32; --dtype auto picks "
                   "float32 here")
    prepared = name in ("float32", "bfloat16")
    return Precision(name=name, dtype=DTYPES[name], prepared=prepared, reason=reason, warning=warning)


def precision_record(precision: Precision) -> dict:
    """What ``config.json`` stores of a run's precision: the resolved name, whether the network was prepared, why,
    and the CPU (model name, the flags that matter, native/packed bf16)."""
    caps = cpu.cpu_capabilities()
    return {"dtype": precision.name, "prepared": precision.prepared, "reason": precision.reason,
            "warning": precision.warning,
            "cpu": {"model_name": caps.model_name, "flags": list(caps.flags), "native_bf16": caps.native_bf16,
                    "packed_bf16": caps.packed_bf16}}


def torch_dtype(name: str) -> torch.dtype:
    """A resolved precision name (``float32``, ``float32-exact``, ``float64``, ``bfloat16``) → the torch dtype
    (ValueError otherwise; ``auto`` goes through :func:`resolve_precision`)."""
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
    """True when this CPU has native bfloat16 instructions (:func:`videomvs.cpu.bf16_supported`)."""
    return cpu.bf16_supported()


class _Float32Head(nn.Module):
    """A depth head (3×3 convolution to one channel + sigmoid) in float32 inside a prepared network.

    The convolution is computed exactly as one matrix product of the nine taps' weights with the (C, H·W) feature
    matrix, followed by a shifted sum of the nine tap maps (zero padding): oneDNN is slow for a one-channel
    output (bfloat16 on an AMX Xeon: 3.9 ms at 320×256 against 1.2 ms for the tap form; float32 on an AVX2 EPYC,
    one thread: 5.0 ms against 1.6 ms for the tap product, whose (9, C) × (C, H·W) orientation is 3× faster than
    (H·W, C) × (C, 9))."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head.float()
        conv = self.head[0]
        self.tap_form = (isinstance(conv, nn.Conv2d) and conv.out_channels == 1 and conv.kernel_size == (3, 3)
                         and conv.padding == (1, 1) and conv.stride == (1, 1) and conv.dilation == (1, 1)
                         and conv.groups == 1)
        if self.tap_form:  # (9, C): row ky·3 + kx holds weight[0, :, ky, kx]
            self.register_buffer("taps", conv.weight.detach()[0].permute(1, 2, 0).reshape(9, -1).contiguous(),
                                 persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.tap_form:
            return self.head(x.float())
        conv = self.head[0]
        batch, channels, height, width = x.shape
        rows = x.permute(0, 2, 3, 1).reshape(batch, height * width, channels).float()  # a view for NHWC input
        taps = torch.matmul(self.taps, rows.transpose(1, 2)).view(batch, 9, height, width)
        taps = torch.nn.functional.pad(taps, (1, 1, 1, 1))
        out = taps[:, 0:1, 0:height, 0:width].clone()
        for t in range(1, 9):
            ky, kx = divmod(t, 3)
            out += taps[:, t:t + 1, ky:ky + height, kx:kx + width]
        if conv.bias is not None:
            out += conv.bias.view(1, 1, 1, 1)
        return self.head[1:](out)


_POST_OPS: dict[str, tuple[str, list[float]]] = {"none": ("none", []), "relu": ("relu", []),
                                                 "relu6": ("hardtanh", [0.0, 6.0])}
"""A :class:`FusedConv2d`'s activation → oneDNN's post-op and its scalars."""


def _packing_runs(dtype: torch.dtype) -> bool:
    """oneDNN pre-packs weights of this dtype on this CPU (float32 always; bfloat16 only with AVX-512/NE-CONVERT)."""
    return dtype not in REDUCED or cpu.cpu_capabilities().packed_bf16


class FusedConv2d(nn.Module):
    """A ``Conv2d`` (optionally followed by ReLU or ReLU6) run as one oneDNN call with a pre-packed weight.

    A plain channels-last convolution reorders its weight into oneDNN's blocked layout on every call and the
    activation is a second pass over the output; at the coarse levels the reorder is most of the time (the
    ConvLSTM's 3×3 1024 → 2048 gate convolution in bfloat16: 23.7 ms plain, 3.1 ms pre-packed), at full resolution
    the activation pass is (measured: conv + ReLU 25 ms, fused 8–11 ms, under load). The weight is packed once per
    input shape (``torch.ops.mkldnn._reorder_convolution_weight``), the convolution and activation run in
    ``torch.ops.mkldnn._convolution_pointwise`` (the kernels torch's inductor uses on the CPU). Same values as
    ``act(conv(x))``, including the input padding that a convolution's own ``pad_input`` adds
    (EfficientNet-Lite0's "same" padding). Falls back to the plain module off the CPU and, for bfloat16, on CPUs
    where oneDNN cannot pre-pack bfloat16 weights (:attr:`videomvs.cpu.CpuCapabilities.packed_bf16`).

    Args:
        conv: the convolution (its weight already in the dtype and layout to run).
        activation: ``"none"``, ``"relu"`` or ``"relu6"``.
    """

    def __init__(self, conv: nn.Conv2d, activation: str = "none") -> None:
        super().__init__()
        if activation not in _POST_OPS:
            raise ValueError(f"activation must be none, relu or relu6, got {activation!r}")
        self.plain = conv
        self.activation = activation
        self._packed: dict[tuple[int, ...], torch.Tensor] = {}

    @property
    def relu(self) -> bool:
        """True when a ReLU was taken in."""
        return self.activation == "relu"

    @property
    def weight(self) -> torch.Tensor:
        return self.plain.weight

    def extra_repr(self) -> str:
        return f"activation={self.activation}"

    def _act(self, y: torch.Tensor) -> torch.Tensor:
        if self.activation == "relu":
            return torch.relu(y)
        return torch.clamp(y, 0.0, 6.0) if self.activation == "relu6" else y

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.plain
        if x.device.type != "cpu" or isinstance(p.padding, str) or not _packing_runs(p.weight.dtype):
            return self._act(p(x.to(p.weight.dtype)))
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
        attr, scalars = _POST_OPS[self.activation]
        return torch.ops.mkldnn._convolution_pointwise(
            x, packed, p.bias, list(p.padding), list(p.stride), list(p.dilation), p.groups, attr, scalars, "")


def _activation_name(module: nn.Module) -> str | None:
    if isinstance(module, nn.ReLU6):
        return "relu6"
    return "relu" if isinstance(module, nn.ReLU) else None


def fuse_convolutions(module: nn.Module) -> int:
    """Replace every ``Conv2d`` of ``module`` by :class:`FusedConv2d` (in place), taking in a ReLU/ReLU6 that follows
    it inside an ``nn.Sequential`` (``nn.Identity`` between them, e.g. a folded BatchNorm, is skipped) or that a
    block declares in its ``FOLD_CHAINS`` (see :func:`fold_batchnorms`); returns the number of convolutions replaced.
    """
    count = 0
    for parent in list(module.modules()):
        if isinstance(parent, FusedConv2d):
            continue
        declared = _declared_activations(parent)
        names = list(parent._modules)
        for i, name in enumerate(names):
            child = parent._modules[name]
            if not isinstance(child, nn.Conv2d):
                continue
            act_name = declared.get(name)
            if act_name is None and isinstance(parent, nn.Sequential):
                j = i + 1
                while j < len(names) and isinstance(parent._modules[names[j]], nn.Identity):
                    j += 1
                if j < len(names) and _activation_name(parent._modules[names[j]]) is not None:
                    act_name = names[j]
            activation = _activation_name(parent._modules[act_name]) if act_name is not None else None
            parent._modules[name] = FusedConv2d(child, activation or "none")
            if act_name is not None and isinstance(parent, nn.Sequential):
                parent._modules[act_name] = nn.Identity()
            count += 1
        for act_name in set(declared.values()):  # every use of a declared activation is now inside a convolution
            parent._modules[act_name] = nn.Identity()
    return count


def _declared_activations(block: nn.Module) -> dict[str, str]:
    """conv name → activation name of a block's ``FOLD_CHAINS`` whose BatchNorm is folded (is ``nn.Identity``) and
    whose activation is still a ReLU/ReLU6 (empty for other modules)."""
    out = {}
    for conv, bn, act in getattr(block, "FOLD_CHAINS", ()):
        if act is None or not hasattr(block, conv):
            continue
        if isinstance(getattr(block, bn), nn.Identity) and _activation_name(getattr(block, act)) is not None:
            out[conv] = act
    return out


def fold_batchnorms(module: nn.Module) -> int:
    """Fold every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` into that convolution (the BatchNorm
    becomes ``nn.Identity``), in place: inside an ``nn.Sequential``, and in blocks that apply them in their
    ``forward`` and declare so in a ``FOLD_CHAINS`` class attribute of ``(conv, batchnorm, activation or None)``
    attribute names (EfficientNet-Lite0's MBConv blocks and stem). Returns the number folded."""
    folded = 0
    for seq in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for first, second in zip(names, names[1:]):
            conv, bn = seq._modules[first], seq._modules[second]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
                seq._modules[first] = fuse_conv_bn_eval(conv.eval(), bn.eval())
                seq._modules[second] = nn.Identity()
                folded += 1
    for block in [m for m in module.modules() if getattr(m, "FOLD_CHAINS", None)]:
        for conv_name, bn_name, _ in block.FOLD_CHAINS:
            conv, bn = getattr(block, conv_name, None), getattr(block, bn_name, None)
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d) and bn.track_running_stats:
                setattr(block, conv_name, fuse_conv_bn_eval(conv.eval(), bn.eval()))
                setattr(block, bn_name, nn.Identity())
                folded += 1
    return folded


def _check_finite(model: nn.Module) -> None:
    """Refuse weights with NaN/inf entries before preparing them: oneDNN's fused ReLU turns a NaN into 0, so the
    prepared network would hide them behind finite, wrong depth (the network as it is propagates them)."""
    from videomvs.errors import WeightsError

    for name, tensor in [*model.named_parameters(), *model.named_buffers()]:
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            source = getattr(model, "weights_path", "the weights")
            raise WeightsError(f"{source}: {name} has non-finite (NaN/inf) values; the network cannot predict "
                               "depth with them")


def prepared_on_cpu(model: nn.Module) -> bool:
    """True when the model's parameters are on the CPU (where oneDNN pre-packing applies)."""
    first = next(model.parameters(), None)
    return first is not None and first.device.type == "cpu"


def for_inference(model: nn.Module, dtype: torch.dtype | Precision) -> nn.Module:
    """The network ready to run in ``dtype`` (eval mode).

    Args:
        model: the network in its full precision (float32 for a float32 or bfloat16 run).
        dtype: a :class:`Precision` (:func:`resolve_precision`), or a torch dtype: float64 → the model as it is,
            float32 → the prepared float32 copy, bfloat16 / float16 → the prepared reduced copy.
    Returns:
        Unprepared (``float32-exact``, ``float64``): the model itself, cast (no copy when it already has that dtype).
        Prepared: a copy with BatchNorms folded (in float32), convolutions cast and in ``channels_last`` (on the CPU
        fused with their activation and run with pre-packed weights, :class:`FusedConv2d`), depth heads in float32
        (their tap form); the state-dict keys of the copy differ (it is for inference only, never saved).
    """
    precision = dtype if isinstance(dtype, Precision) else resolve_precision(dtype)
    model = model.eval()
    done = getattr(model, "prepared_for", None)
    if done is not None:  # already a prepared copy (e.g. another predictor's model)
        if done != precision.name:
            raise ValueError(f"this network was prepared for {done} inference; pass the original network to run "
                             f"it in {precision.name}")
        return model
    if not precision.prepared:
        return model.to(precision.dtype)
    _check_finite(model)
    prepared = copy.deepcopy(model).float().eval()
    fold_batchnorms(prepared)
    decoder = getattr(prepared, "decoder", None)
    heads = {n: c for n, c in decoder.named_children() if n.startswith("head_")} if decoder is not None else {}
    for name in heads:  # detached while the rest is cast, so their weights are never rounded
        setattr(decoder, name, nn.Identity())
    prepared = prepared.to(precision.dtype).to(memory_format=torch.channels_last)
    if prepared_on_cpu(prepared) and torch.backends.mkldnn.is_available():
        fuse_convolutions(prepared)
    for name, head in heads.items():
        setattr(decoder, name, _Float32Head(head.to(memory_format=torch.channels_last)))
    prepared.prepared_for = precision.name
    return prepared.eval()
