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


PLANE_CHUNK = 4
"""Depth planes sampled at a time in :func:`gathered_cost_volume` (measured fastest on onnxruntime's CPU provider:
1 plane makes the per-pixel products too small, 8 or more spill the caches)."""


def _bilinear_taps(grid_nd2: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The four bilinear taps of ``grid_sample(align_corners=True, padding_mode="zeros")`` for every sample.

    Args:
        grid_nd2: (..., 2) normalised sample positions (x, y) in [−1, 1] (outside: zeros).
        height, width: size of the sampled map.

    Returns:
        ``(flat, weight)``, each (..., 4): the taps' row-major pixel index ``y·W + x`` and bilinear weight, in the
        order (x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1); a tap outside the map (or of a non-finite
        position) has weight 0 and index ``H·W`` (a zero row appended to the sampled table).
    """
    x = (grid_nd2[..., 0] + 1) / 2 * (width - 1)
    y = (grid_nd2[..., 1] + 1) / 2 * (height - 1)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], dim=-1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], dim=-1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=-1)
    inside = (xs >= 0) & (xs <= width - 1) & (ys >= 0) & (ys <= height - 1)  # False for NaN
    flat = torch.where(inside, ys * width + xs, torch.full_like(xs, height * width)).long()
    return flat, torch.where(inside, weight, torch.zeros_like(weight))


def gathered_cost_volume(
    ref_half_bchw: torch.Tensor,
    measurement_half_mchw: torch.Tensor,
    grids_mdhw2: torch.Tensor,
    frame_weights_m: torch.Tensor,
    plane_chunk: int = PLANE_CHUNK,
) -> torch.Tensor:
    """The plane-sweep dot-product cost volume from precomputed sampling grids, for an ONNX graph.

    Computes what ``geometry.cost_volume`` computes (bilinear samples of the measurement features, zeros outside,
    dot product with the reference features over the C channels divided by C, mean over the frames) as a gather of
    the four taps per sample and one small matrix product per pixel: on onnxruntime's CPU provider this is about
    4× faster than ``GridSample`` (docs/deployment.md), same values to float rounding.

    Args:
        ref_half_bchw: (1, C, H, W) reference features at 1/2.
        measurement_half_mchw: (M, C, H, W) measurement features, in cost-volume order.
        grids_mdhw2: (M, D, H, W, 2) ``geometry.plane_sweep_grid`` of every frame.
        frame_weights_m: (M,) weight of each frame's cost: 1/n for the n real frames, 0 for padding.
        plane_chunk: planes gathered at a time (bounds the M×chunk×4 taps × C values per pixel in memory).

    Returns:
        (1, D, H, W) ``Σ_m weight_m · Σ_c ref_c · warped_mc / C``.
    """
    n_frames, channels, height, width = measurement_half_mchw.shape
    n_pixels, n_planes = height * width, grids_mdhw2.shape[1]
    table = measurement_half_mchw.permute(0, 2, 3, 1).reshape(n_frames, n_pixels, channels)
    table = torch.cat([table, table.new_zeros(n_frames, 1, channels)], dim=1).reshape(-1, channels)
    frame_offset = (torch.arange(n_frames) * (n_pixels + 1)).view(1, n_frames, 1, 1)
    ref = ref_half_bchw.permute(0, 2, 3, 1).reshape(n_pixels, channels, 1)
    grids = grids_mdhw2.permute(2, 3, 0, 1, 4).reshape(n_pixels, n_frames, n_planes, 2)  # pixel-major
    chunks = []
    for start in range(0, n_planes, plane_chunk):
        stop = min(start + plane_chunk, n_planes)
        flat, weight = _bilinear_taps(grids[:, :, start:stop], height, width)  # P, M, d, 4
        taps = table[(flat + frame_offset).reshape(-1)].reshape(n_pixels, -1, channels)  # P, M·d·4, C
        dots = torch.matmul(taps, ref).reshape(n_pixels, n_frames, stop - start, 4)
        chunks.append(torch.sum(dots * weight, dim=-1) / channels)  # P, M, d
    cost = torch.cat(chunks, dim=2) if len(chunks) > 1 else chunks[0]
    cost = torch.sum(cost * frame_weights_m.view(1, n_frames, 1), dim=1)  # P, D
    return cost.t().reshape(1, n_planes, height, width)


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
