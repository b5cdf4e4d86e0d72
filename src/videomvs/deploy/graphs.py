"""The networks of one online step as fixed-shape graphs (exported by :mod:`videomvs.deploy.export`).

One online step of DeepVideoMVS (``PairNet.step`` / ``FusionNet.step``) is split where the host has to do
geometry that ONNX cannot express well (matrix inverses, a z-buffer with max-collisions) or should not do (the
keyframe buffer). Each graph below wraps the network's own modules, so the exported graph computes what
:meth:`videomvs.models.PairNet.step` computes. Where the cost volume is computed is the export's ``cost_volume``
layout: ``host`` (default) exports ``encoder``, ``graph`` exports ``cost_encoder`` in its place:

==============  ======================================================  =============================================
graph           inputs → outputs                                        the network's code it runs
==============  ======================================================  =============================================
features        image → FPN features 1/2 … 1/16                         ``PairNet.features``
encoder         features, cost volume (host-computed) → encoder skips   ``PairNet.encode``
(host)          1/2 … 1/16, bottleneck
cost_encoder    features, measurement 1/2 features, sampling grids,     bilinear taps gathered + dot product (what
(graph)         frame weights → encoder skips 1/2 … 1/16, bottleneck    ``geometry.cost_volume`` computes), ``encode``
cell            bottleneck, previous hidden + cell, 1/32 depth          ``geometry.inverse_warp`` of the hidden
                hypothesis, ``prev_T_cur``, 1/32 K → hidden, cell       state, ``FusionNet.cell`` (fusion only)
decoder         image, skips, bottleneck (pair) or hidden (fusion)      ``PairNet.decode``
                → sigmoid, inverse depth and depth at 1/16 … 1/1
==============  ======================================================  =============================================

The host (``videomvs.deploy.runtime``) computes with ``videomvs.geometry`` the cost volume (``host``: the fused
kernel the PyTorch backend runs) or its plane-sweep sampling grids (``graph``: ``plane_sweep_grid``; needs
``inv(world_T_src)`` and ``inv(K)``), the relative pose and the z-buffered depth hypothesis of the fusion state
(``project_depth_zbuffer``), see ``docs/deployment.md``.
"""

from __future__ import annotations

import torch
from torch import nn

from videomvs import geometry
from videomvs.geometry.cost_volumes import PLANE_CHUNK, gathered_cost_volume
from videomvs.models import FusionNet, PairNet

SCALES = ("sixteenth", "eighth", "quarter", "half", "full")
"""Decoder output scales, coarsest first (the order of :class:`videomvs.models.decoder.DepthOutput`)."""
FEATURE_NAMES = ("features_half", "features_quarter", "features_eighth", "features_sixteenth")
"""Names of the four FPN outputs (1/2 … 1/16), inputs of the encoder / cost_encoder graph."""
COST_VOLUME_NAME = "cost_volume"
"""Name of the ``encoder`` graph's cost-volume input, (1, D, H/2, W/2)."""
SKIP_NAMES = ("skip_half", "skip_quarter", "skip_eighth", "skip_sixteenth")
"""Names of the four encoder skips (1/2 … 1/16), inputs of the decoder graph."""
DECODER_OUTPUTS = tuple(f"{kind}_{scale}" for kind in ("sigmoid", "inverse_depth", "depth") for scale in SCALES)
"""The decoder graph's outputs: ``sigmoid_*``, ``inverse_depth_*``, ``depth_*`` at every scale."""


class FeaturesGraph(nn.Module):
    """image (1, 3, H, W) → the four FPN features (``PairNet.features``)."""

    def __init__(self, model: PairNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, image_b3hw: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model.features(image_b3hw))


class EncoderGraph(nn.Module):
    """Features + the host's cost volume → encoder skips and bottleneck (``PairNet.encode``; ``host`` layout)."""

    def __init__(self, model: PairNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, half: torch.Tensor, quarter: torch.Tensor, eighth: torch.Tensor, sixteenth: torch.Tensor,
                cost_volume_bdhw: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Args: the four FPN features (1, C, H/2^k, W/2^k), k = 1 … 4; the cost volume (1, D, H/2, W/2).

        Returns:
            The four skips (1/2 … 1/16) and the (1, 16h, H/32, W/32) bottleneck.
        """
        skips, bottleneck = self.model.encode((half, quarter, eighth, sixteenth), cost_volume_bdhw)
        return (*skips, bottleneck)


class CostEncoderGraph(nn.Module):
    """Features + measurement features + sampling grids + frame weights → encoder skips and bottleneck."""

    def __init__(self, model: PairNet, plane_chunk: int = PLANE_CHUNK) -> None:
        super().__init__()
        self.model = model
        self.plane_chunk = plane_chunk

    def forward(self, half: torch.Tensor, quarter: torch.Tensor, eighth: torch.Tensor, sixteenth: torch.Tensor,
                measurement_half_mchw: torch.Tensor, grids_mdhw2: torch.Tensor, frame_weights_m: torch.Tensor
                ) -> tuple[torch.Tensor, ...]:
        cost = gathered_cost_volume(half, measurement_half_mchw, grids_mdhw2, frame_weights_m, self.plane_chunk)
        skips, bottleneck = self.model.encode((half, quarter, eighth, sixteenth), cost)
        return (*skips, bottleneck)


class WarpedCellGraph(nn.Module):
    """Hidden-state warp (``geometry.inverse_warp`` with the 1/32 depth hypothesis) + the recurrent cell."""

    def __init__(self, model: FusionNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, bottleneck: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor,
                warp_depth_b1hw: torch.Tensor, prev_T_cur: torch.Tensor, K_lstm_b33: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        warped = geometry.inverse_warp(hidden, warp_depth_b1hw, prev_T_cur, K_lstm_b33, min_depth=0.01)
        hidden_next, cell_next = self.model.cell(bottleneck, warped, cell)
        return hidden_next, cell_next, warped


class NaiveCellGraph(nn.Module):
    """The recurrent cell on the unwarped previous state (``ArchConfig.fusion == "naive"``)."""

    def __init__(self, model: FusionNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, bottleneck: torch.Tensor, hidden: torch.Tensor, cell: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.model.cell(bottleneck, hidden, cell)


class DecoderGraph(nn.Module):
    """Image + skips + bottleneck (pair) or hidden state (fusion) → sigmoid, inverse depth, depth at five scales."""

    def __init__(self, model: PairNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, image_b3hw: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor, s2: torch.Tensor,
                s3: torch.Tensor, bottom: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model.decode(image_b3hw, [s0, s1, s2, s3], bottom)
        return (*out.sigmoids, *out.inverse_depths, *out.depths)
