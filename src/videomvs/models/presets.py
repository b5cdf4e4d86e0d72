"""Named architecture presets and their cost: parameter count, FLOPs and weights-file size.

========  ===========================================  ==========  ==============================================
preset    architecture                                 train size  purpose
========  ===========================================  ==========  ==============================================
paper     :class:`~videomvs.models.ArchConfig` defaults  256×256    the paper's networks (64 planes, h = 32)
          (64 planes, hyper_channels 32)
small     32 planes, hyper_channels 16                 128×128    trainable on a few CPU cores in hours;
                                                                  fusion fp16 weights ≈ 21.6 MB
========  ===========================================  ==========  ==============================================

The numbers below are computed by :func:`preset_cost` (``python scripts/preset_costs.py`` prints them); FLOPs count
a multiply–add as 2 FLOPs (``torch.utils.flop_counter``), for one forward pass with one measurement frame at the
preset's training size, and leave out grid sampling and element-wise operations:

=======  ======  ============  ===============  ====================
preset   net     parameters    fp16 file (MB)   GFLOPs / forward
=======  ======  ============  ===============  ====================
paper    pair    15,799,821    31.7             26.38 (256×256)
paper    fusion  34,674,189    69.4             28.80 (256×256)
small    pair     6,057,949    12.2              2.20 (128×128)
small    fusion  10,776,541    21.6              2.35 (128×128)
=======  ======  ============  ===============  ====================

The MnasNet backbone and the FPN (≈ 3.1 M parameters) are the same in every preset: the official (and ImageNet)
backbone weights fit both. The preset is a training-time choice; the weights file stores the resolved
architecture, so ``videomvs predict`` rebuilds the right network from any file.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Mapping

from videomvs.models.networks import ArchConfig, build_network

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "small": {"n_planes": 32, "hyper_channels": 16},
}
"""Architecture arguments of each preset, on top of the :class:`ArchConfig` defaults."""

TRAIN_SIZES: dict[str, tuple[int, int]] = {
    "paper": (256, 256),
    "small": (128, 128),
}
"""(width, height) each preset is trained at (the supplementary's 256×256 for the paper)."""


def inference_size(train_height: int) -> tuple[int, int]:
    """Default prediction input (width, height) for a network trained at ``train_height`` rows.

    Training crops to the training size's aspect ratio and resizes (256×256 for the paper); prediction keeps the
    whole frame at the same height and pixel scale, 5:4 like the official 320×256, width rounded to a multiple
    of 32 — so a 128×128-trained model runs at 160×128.
    """
    h = int(train_height)
    return max(32, int(round(h * 1.25 / 32)) * 32), h


def preset_names() -> list[str]:
    """The known preset names."""
    return list(PRESETS)


def arch_from_preset(name: str, overrides: Mapping[str, Any] | None = None) -> ArchConfig:
    """The :class:`ArchConfig` of preset ``name`` with ``overrides`` (field → value) applied on top.

    Raises:
        ValueError: an unknown preset or architecture field.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown architecture preset {name!r} (known: {', '.join(PRESETS)})")
    values = dict(PRESETS[name])
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    known = {f.name for f in fields(ArchConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown architecture arguments {unknown} (known: {sorted(known)})")
    return ArchConfig(**values)


@dataclass(frozen=True)
class PresetCost:
    """Size and compute of one network: ``parameters`` (learnable), ``buffers`` (BatchNorm statistics),
    ``fp16_bytes`` (tensor bytes of an fp16 weights file, header excluded), ``flops`` (one forward pass)."""

    parameters: int
    buffers: int
    fp16_bytes: int
    flops: int
    image_size: tuple[int, int]


def count_parameters(network: str, arch: ArchConfig) -> tuple[int, int]:
    """(learnable parameters, buffer elements) of ``network`` (``pair``/``fusion``) with ``arch``."""
    model = build_network(network, **arch.to_dict())
    return sum(p.numel() for p in model.parameters()), sum(b.numel() for b in model.buffers())


def count_flops(network: str, arch: ArchConfig, image_size: tuple[int, int], n_measurement: int = 1) -> int:
    """FLOPs (2 per multiply–add) of one forward pass of ``network`` at ``image_size = (width, height)``.

    Counted with :class:`torch.utils.flop_counter.FlopCounterMode` (convolutions and matrix products; grid
    sampling and element-wise operations are not counted). For the fusion network the count is for a step
    that has a previous state (hidden-state warp included).
    """
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    width, height = image_size
    model = build_network(network, **arch.to_dict()).eval()
    image = torch.zeros(1, 3, height, width)
    K = torch.tensor([[0.8 * width, 0.0, width / 2.0], [0.0, 0.8 * width, height / 2.0], [0.0, 0.0, 1.0]])[None]
    pose = torch.eye(4)[None]
    src_pose = pose.clone()
    src_pose[:, 0, 3] = 0.1
    with torch.no_grad():
        state = None
        if network == "fusion":
            state = model(image, [image] * n_measurement, pose, [src_pose] * n_measurement, K).state
        with FlopCounterMode(display=False) as counter:
            model(image, [image] * n_measurement, pose, [src_pose] * n_measurement, K, state=state)
    return int(counter.get_total_flops())


def preset_cost(name: str, network: str, image_size: tuple[int, int] | None = None) -> PresetCost:
    """Parameters, fp16 weights size and forward FLOPs of ``network`` in preset ``name``.

    Args:
        name: a key of :data:`PRESETS`.
        network: ``pair`` or ``fusion``.
        image_size: (width, height) for the FLOPs; default the preset's training size.
    """
    arch = arch_from_preset(name)
    size = image_size or TRAIN_SIZES[name]
    params, buffers = count_parameters(network, arch)
    # fp16 file: floating tensors in 2 bytes; BatchNorm's num_batches_tracked (int64) keeps 8 bytes
    model = build_network(network, **arch.to_dict())
    fp16 = sum(t.numel() * (2 if t.is_floating_point() else t.element_size()) for t in model.state_dict().values())
    return PresetCost(params, buffers, int(fp16), count_flops(network, arch, size), tuple(size))
