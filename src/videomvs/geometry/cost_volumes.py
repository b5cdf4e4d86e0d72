"""The plane-sweep dot-product cost volume: one interface, its implementations side by side.

Every implementation computes, for reference pixel ``p``, plane ``d`` and the M measurement frames,
``Σ_m Σ_c ref_c(p) · src_mc(warp_d(p)) / (C · M)`` — bilinear samples (``grid_sample(align_corners=True)``
positions, zeros outside the image) of the source features at the plane-sweep positions of
:func:`videomvs.geometry.plane_sweep_grid`, dot product with the reference features, mean over the frames.
They differ in how:

=============  ==========================================================================  ====================
kernel         how                                                                         where it runs
=============  ==========================================================================  ====================
``fused``      one Numba pass, warp + dot product, no warped features; sample positions   CPU, constant poses
               in float64 (:mod:`videomvs.geometry.fused_cost`, forward and backward)      (the default there)
``reference``  ``grid_sample`` of each frame over all planes, then dot product (the        anywhere; gradients
               official algorithm; :func:`videomvs.geometry.plane_sweep_cost`)             through poses too
``gathered``   the four bilinear taps gathered from precomputed grids, one small matrix    anywhere (the ONNX
               product per pixel (what the ONNX ``cost_encoder`` graph exports)            ``graph`` layout)
=============  ==========================================================================  ====================

:func:`cost_volume` picks one by name (``method``), ``auto`` the first available of :data:`AUTO_ORDER`. A new
kernel is one new :class:`CostVolumeKernel` subclass registered in :data:`KERNELS`. (The self-supervised losses'
warp, :func:`videomvs.geometry.inverse_warp`, is view synthesis from a depth map, not a plane sweep.)
"""

from __future__ import annotations

from typing import Sequence

import torch

from videomvs.geometry._checks import check_frame_count
from videomvs.geometry.warp import plane_sweep_cost, plane_sweep_grid

PLANE_CHUNK = 4
"""Depth planes sampled at a time by the gathered kernel (measured fastest on onnxruntime's CPU provider: 1 plane
makes the per-pixel products too small, 8 or more spill the caches)."""


class CostVolumeKernel:
    """One implementation of the cost volume. Subclasses set :attr:`name` and implement :meth:`compute`."""

    name: str = ""
    """The ``method`` name that selects it."""

    def available(self, ref_features_bchw: torch.Tensor, constant_geometry: bool) -> bool:
        """Whether it can run on these features (device, installed packages) and geometry (``constant_geometry``:
        no pose, intrinsics or plane depth needs a gradient)."""
        return True

    def compute(self, ref_features_bchw: torch.Tensor, src_features: Sequence[torch.Tensor],
                world_T_ref: torch.Tensor, world_T_srcs: Sequence[torch.Tensor], K_b33: torch.Tensor,
                depths_d: torch.Tensor, official_grid: bool) -> torch.Tensor:
        """The (B, D, H, W) cost volume (arguments as :func:`cost_volume`)."""
        raise NotImplementedError


class ReferenceCost(CostVolumeKernel):
    """``grid_sample`` of each frame, dot product, frames summed in order and divided by their count."""

    name = "reference"

    def compute(self, ref_features_bchw, src_features, world_T_ref, world_T_srcs, K_b33, depths_d, official_grid):
        batch, _, height, width = ref_features_bchw.shape
        fused = ref_features_bchw.new_zeros(batch, depths_d.shape[0], height, width)
        for features, pose in zip(src_features, world_T_srcs):
            fused += plane_sweep_cost(ref_features_bchw, features, world_T_ref, pose, K_b33, depths_d,
                                      official_grid=official_grid)
        fused /= len(src_features)
        return fused


class FusedCost(CostVolumeKernel):
    """The Numba kernel (:func:`videomvs.geometry.fused_cost.fused_cost_volume`): CPU tensors, constant geometry."""

    name = "fused"

    def available(self, ref_features_bchw: torch.Tensor, constant_geometry: bool) -> bool:
        from videomvs.geometry.fused_cost import fused_available

        return ref_features_bchw.device.type == "cpu" and constant_geometry and fused_available()

    def compute(self, ref_features_bchw, src_features, world_T_ref, world_T_srcs, K_b33, depths_d, official_grid):
        from videomvs.geometry.fused_cost import fused_cost_volume

        return fused_cost_volume(ref_features_bchw, src_features, world_T_ref, world_T_srcs, K_b33, depths_d,
                                 official_grid=official_grid)


class GatheredCost(CostVolumeKernel):
    """Sampling grids of every frame (:func:`videomvs.geometry.plane_sweep_grid`), then
    :func:`gathered_cost_volume` with equal frame weights: the ONNX ``cost_encoder`` graph's formulation."""

    name = "gathered"

    def compute(self, ref_features_bchw, src_features, world_T_ref, world_T_srcs, K_b33, depths_d, official_grid):
        batch, _, height, width = ref_features_bchw.shape
        out = []
        for b in range(batch):
            grids = torch.cat([plane_sweep_grid(world_T_ref[b:b + 1], pose[b:b + 1], K_b33[b:b + 1], depths_d,
                                                height, width, official_grid=official_grid)
                               for pose in world_T_srcs])
            weights = ref_features_bchw.new_full((len(src_features),), 1.0 / len(src_features))
            srcs = torch.cat([f[b:b + 1] for f in src_features])
            out.append(gathered_cost_volume(ref_features_bchw[b:b + 1], srcs, grids, weights))
        return torch.cat(out)


KERNELS: dict[str, CostVolumeKernel] = {k.name: k for k in (FusedCost(), ReferenceCost(), GatheredCost())}
"""Every cost-volume kernel by name."""
AUTO_ORDER: tuple[str, ...] = ("fused", "reference")
"""What ``method="auto"`` tries, in order: the first available kernel runs."""


def cost_volume(
    ref_features_bchw: torch.Tensor,
    src_features: Sequence[torch.Tensor],
    world_T_ref: torch.Tensor,
    world_T_srcs: Sequence[torch.Tensor],
    K_b33: torch.Tensor,
    depths_d: torch.Tensor,
    *,
    official_grid: bool = True,
    method: str = "auto",
) -> torch.Tensor:
    """Cost volume averaged over several measurement frames (summed in the given order, divided by their count).

    Args:
        ref_features_bchw: (B, C, H, W) reference features at the cost-volume resolution.
        src_features: M tensors (B, C, H, W), the measurement features.
        world_T_ref: (B, 4, 4) reference pose; world_T_srcs: M poses (B, 4, 4).
        K_b33: (B, 3, 3) intrinsics at the feature resolution.
        depths_d: (D,) plane depths (see :func:`videomvs.geometry.depth_planes`).
        official_grid: the official grid normalisation quirk (see :func:`videomvs.geometry.plane_sweep_grid`).
        method: a :data:`KERNELS` name, or ``auto`` (default): the first available of :data:`AUTO_ORDER` — the
            fused kernel for CPU tensors whose poses and intrinsics need no gradient, else the reference.
    Returns:
        (B, D, H, W) cost volume (the fused kernel returns channels-last strides).
    Raises:
        ValueError: an unknown ``method``, or a kernel asked for where it cannot run.
    """
    check_frame_count(src_features, world_T_srcs)
    constant = not any(t.requires_grad for t in (world_T_ref, K_b33, depths_d, *world_T_srcs))
    if method == "auto":
        kernel = next(KERNELS[n] for n in AUTO_ORDER if KERNELS[n].available(ref_features_bchw, constant))
    elif method in KERNELS:
        kernel = KERNELS[method]
    else:
        raise ValueError(f"method must be 'auto' or one of {', '.join(repr(n) for n in KERNELS)}, got {method!r}")
    return kernel.compute(ref_features_bchw, list(src_features), world_T_ref, list(world_T_srcs), K_b33, depths_d,
                          official_grid)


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
    """The plane-sweep dot-product cost volume from precomputed sampling grids (the ONNX graph's formulation).

    Computes what :func:`cost_volume` computes as a gather of the four taps per sample and one small matrix product
    per pixel: on onnxruntime's CPU provider this is about 4× faster than ``GridSample`` (docs/deployment.md), same
    values to float rounding.

    Args:
        ref_half_bchw: (1, C, H, W) reference features at 1/2.
        measurement_half_mchw: (M, C, H, W) measurement features, in cost-volume order.
        grids_mdhw2: (M, D, H, W, 2) :func:`videomvs.geometry.plane_sweep_grid` of every frame.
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
