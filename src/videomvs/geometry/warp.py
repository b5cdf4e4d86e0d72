"""Plane-sweep grids and the per-frame reference cost, z-buffered depth reprojection and depth-based inverse
warping (the cost volume's implementations: :mod:`videomvs.geometry.cost_volumes`).

Conventions: ``docs/conventions.md``. Reference/destination camera = the one we predict for; source/measurement
camera = the one whose pixels are sampled. ``src_T_ref = inv(world_T_src) @ world_T_ref``.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import torch
import torch.nn.functional as F

from videomvs.geometry._checks import check_same, check_shape
from videomvs.geometry.camera import (
    backproject_depth,
    normalize_pixel_coordinates,
    project_points,
    transform_points,
)


@lru_cache(maxsize=16)
def _homography_grid(height: int, width: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(3, H·W) homogeneous pixel grid, row-major (x fastest), as the official warp grid (cached per size, dtype
    and device; callers must not modify it)."""
    with torch.inference_mode(False):  # a normal tensor, usable with autograd later
        xs = torch.linspace(0, width - 1, width, dtype=torch.float64)
        ys = torch.linspace(0, height - 1, height, dtype=torch.float64)
        v, u = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3).t()
        return grid.to(dtype=dtype, device=device)


def plane_sweep_grid(
    world_T_ref: torch.Tensor,
    world_T_src: torch.Tensor,
    K_b33: torch.Tensor,
    depths_d: torch.Tensor,
    height: int,
    width: int,
    *,
    official_grid: bool = True,
) -> torch.Tensor:
    """Sampling grids that warp a source image onto the reference view for every depth plane.

    For reference pixel ``p = (x, y, 1)`` and plane depth ``d``: ``q = K R K⁻¹ p + K t / d`` with
    ``[R|t] = src_T_ref``, then ``q_xy / (q_z + 1e-8)``. With ``official_grid=True`` (default, as the official code)
    the grid is normalised as ``(x − W/2)/(W/2)`` and meant for ``grid_sample(align_corners=True)``, i.e. the
    effective sample position is ``x·(W−1)/W``; with ``False`` it is normalised exactly (``x·2/(W−1) − 1``).

    Args:
        world_T_ref: (B, 4, 4) reference camera-to-world pose.
        world_T_src: (B, 4, 4) source camera-to-world pose.
        K_b33: (B, 3, 3) intrinsics at the feature resolution.
        depths_d: (D,) plane depths in metres.
        height, width: feature map size.
    Returns:
        (B, D, H, W, 2) grids for ``grid_sample(..., align_corners=True)``.
    """
    check_shape(world_T_ref, "world_T_ref", ["B", 4, 4])
    check_shape(world_T_src, "world_T_src", [world_T_ref.shape[0], 4, 4])
    check_shape(K_b33, "K_b33", [world_T_ref.shape[0], 3, 3])
    check_shape(depths_d, "depths_d", ["D"])
    check_same(world_T_ref, (world_T_src, "world_T_src"), (K_b33, "K_b33"), (depths_d, "depths_d"))
    batch = world_T_ref.shape[0]
    src_T_ref = torch.inverse(world_T_src).bmm(world_T_ref)
    R = src_T_ref[:, 0:3, 0:3]
    t = src_T_ref[:, 0:3, 3].unsqueeze(-1)
    Kt = K_b33.bmm(t)  # B,3,1
    KRKinv = K_b33.bmm(R).bmm(torch.inverse(K_b33))
    uv1 = _homography_grid(height, width, world_T_ref.dtype, world_T_ref.device)
    KRKinv_uv = KRKinv.bmm(uv1.unsqueeze(0).expand(batch, 3, height * width))  # B,3,HW
    # one division per plane, exactly as the official loop (``Kt / this_depth``)
    warped = KRKinv_uv.unsqueeze(1) + Kt.unsqueeze(1) / depths_d.view(1, -1, 1, 1)  # B,D,3,HW
    warped = warped.transpose(2, 3)  # B,D,HW,3
    xy = warped[..., 0:2] / (warped[..., 2].unsqueeze(-1) + 1e-8)
    xy = xy.view(batch, -1, height, width, 2)
    if official_grid:
        wn, hn = width / 2.0, height / 2.0
        gx = (xy[..., 0] - wn) / wn
        gy = (xy[..., 1] - hn) / hn
        return torch.stack([gx, gy], dim=-1)
    return normalize_pixel_coordinates(xy, height, width)


def plane_sweep_cost(
    ref_features_bchw: torch.Tensor,
    src_features_bchw: torch.Tensor,
    world_T_ref: torch.Tensor,
    world_T_src: torch.Tensor,
    K_b33: torch.Tensor,
    depths_d: torch.Tensor,
    *,
    official_grid: bool = True,
    max_chunk_elements: int = 2**25,
) -> torch.Tensor:
    """Dot-product cost volume of one measurement frame: ``Σ_c ref_c · warped_c / C`` per plane.

    The source features are warped with :func:`plane_sweep_grid` (bilinear, zeros outside).

    Args:
        ref_features_bchw: (B, C, H, W) reference features.
        src_features_bchw: (B, C, H, W) measurement features.
        world_T_ref, world_T_src: (B, 4, 4) camera-to-world poses.
        K_b33: (B, 3, 3) intrinsics at the feature resolution.
        depths_d: (D,) plane depths.
        max_chunk_elements: planes are warped in chunks of at most this many feature values.
    Returns:
        (B, D, H, W) cost volume (plane 0 = the first depth of ``depths_d``).
    """
    check_shape(ref_features_bchw, "ref_features_bchw", ["B", "C", "H", "W"])
    check_shape(src_features_bchw, "src_features_bchw", list(ref_features_bchw.shape))
    batch, channels, height, width = ref_features_bchw.shape
    grid = plane_sweep_grid(world_T_ref, world_T_src, K_b33, depths_d, height, width, official_grid=official_grid)
    n_planes = depths_d.shape[0]
    cost = ref_features_bchw.new_empty(batch, n_planes, height, width)
    # planes in chunks: one grid_sample per chunk (≈ 3× faster than per plane, same values), bounded memory
    chunk = max(1, min(n_planes, max_chunk_elements // max(1, channels * height * width)))
    ref = ref_features_bchw.unsqueeze(2)
    for s in range(0, n_planes, chunk):
        e = min(s + chunk, n_planes)
        grid_chunk = grid[:, s:e].reshape(batch, (e - s) * height, width, 2)
        warped = F.grid_sample(src_features_bchw, grid_chunk, mode="bilinear", padding_mode="zeros",
                               align_corners=True).view(batch, channels, e - s, height, width)
        cost[:, s:e] = torch.sum(ref * warped, dim=1) / channels
    return cost


def project_depth_zbuffer(
    depth_src_b1hw: torch.Tensor,
    K_src_b33: torch.Tensor,
    K_dst_b33: torch.Tensor,
    dst_T_src: torch.Tensor,
    out_height: int,
    out_width: int,
    *,
    keep: Literal["farthest", "nearest"] = "farthest",
) -> torch.Tensor:
    """Render a depth map into another camera by splatting its points to the nearest pixel with a z-buffer.

    Points are lifted with ``K_src``, moved with ``dst_T_src``, projected with ``K_dst`` and rounded
    (``torch.round``, halves to even); points inside ``0 ≤ u < W_out, 0 ≤ v < H_out`` are kept. The value is
    ``max(z, 0)``. When several points hit one pixel, ``keep="farthest"`` keeps the largest z — what the official
    implementation does (it sorts by z descending and keeps the first) — and ``keep="nearest"`` the smallest
    positive z (a conventional z-buffer). Pixels without a point are 0.

    Args:
        depth_src_b1hw: (B, 1, H, W) source depth in metres.
        K_src_b33: (B, 3, 3) intrinsics of the source depth map.
        K_dst_b33: (B, 3, 3) intrinsics of the output grid.
        dst_T_src: (B, 4, 4) transform from the source camera to the destination camera.
        out_height, out_width: output size.
        keep: collision rule.
    Returns:
        (B, 1, out_height, out_width) depth in the destination camera.
    """
    check_shape(depth_src_b1hw, "depth_src_b1hw", ["B", 1, "H", "W"])
    batch = depth_src_b1hw.shape[0]
    check_shape(dst_T_src, "dst_T_src", [batch, 4, 4])
    check_shape(K_dst_b33, "K_dst_b33", [batch, 3, 3])
    check_same(depth_src_b1hw, (dst_T_src, "dst_T_src"), (K_src_b33, "K_src_b33"), (K_dst_b33, "K_dst_b33"))
    if keep not in ("farthest", "nearest"):
        raise ValueError(f"keep must be 'farthest' or 'nearest', got {keep!r}")
    points_src = backproject_depth(depth_src_b1hw, K_src_b33).permute(0, 2, 3, 1)  # B,H,W,3
    points_dst = transform_points(dst_T_src[:, None], points_src).reshape(batch, -1, 3)
    z = torch.relu(points_dst[..., 2])
    pixels = torch.round(project_points(points_dst, K_dst_b33.unsqueeze(1))).long()  # B,N,2
    u, v = pixels[..., 0], pixels[..., 1]
    valid = (u >= 0) & (v >= 0) & (u < out_width) & (v < out_height)
    if keep == "nearest":
        valid = valid & (z > 0)
    n_pix = out_height * out_width
    flat = torch.where(valid, v * out_width + u, torch.full_like(u, n_pix))  # invalid -> dump slot
    fill = 0.0 if keep == "farthest" else float("inf")
    canvas = z.new_full((batch, n_pix + 1), fill)
    canvas.scatter_reduce_(1, flat, z, reduce="amax" if keep == "farthest" else "amin", include_self=True)
    canvas = canvas[:, :n_pix]
    if keep == "nearest":
        canvas = torch.where(torch.isinf(canvas), torch.zeros_like(canvas), canvas)
    return canvas.view(batch, 1, out_height, out_width)


def downsample_nearest(depth_b1hw: torch.Tensor, factor: int) -> torch.Tensor:
    """Nearest down-sampling by an integer factor, taking pixel ``(factor·r, factor·c)`` (as the official code).

    Args:
        depth_b1hw: (B, 1, H, W).
        factor: e.g. 16.
    Returns:
        (B, 1, H // factor, W // factor).
    """
    check_shape(depth_b1hw, "depth_b1hw", ["B", "C", "H", "W"])
    return F.interpolate(depth_b1hw, scale_factor=1.0 / factor, mode="nearest")


def inverse_warp(
    image_src_bchw: torch.Tensor,
    depth_dst_b1hw: torch.Tensor,
    src_T_dst: torch.Tensor,
    K_b33: torch.Tensor,
    *,
    min_depth: float | None = 0.01,
) -> torch.Tensor:
    """Warp a source image into the destination view using the destination depth (backward warping).

    Each destination pixel is lifted with its depth, moved into the source camera with ``src_T_dst``
    (z clamped at 0), projected with ``K`` and the source is sampled there (bilinear, zeros outside,
    ``align_corners=True`` on the pixel-centre grid). Where ``depth ≤ min_depth`` the output is 0
    (``min_depth=None`` disables the mask). This is the official hidden-state warp.

    Args:
        image_src_bchw: (B, C, H, W) source image or feature map.
        depth_dst_b1hw: (B, 1, H, W) destination depth in metres.
        src_T_dst: (B, 4, 4) ``inv(world_T_src) @ world_T_dst``.
        K_b33: (B, 3, 3) intrinsics at this resolution (same for both views).
        min_depth: validity threshold.
    Returns:
        (B, C, H, W) source sampled in the destination view.
    """
    check_shape(image_src_bchw, "image_src_bchw", ["B", "C", "H", "W"])
    batch, _, height, width = image_src_bchw.shape
    check_shape(depth_dst_b1hw, "depth_dst_b1hw", [batch, 1, height, width])
    check_shape(src_T_dst, "src_T_dst", [batch, 4, 4])
    check_same(image_src_bchw, (depth_dst_b1hw, "depth_dst_b1hw"), (src_T_dst, "src_T_dst"), (K_b33, "K_b33"))
    points_dst = backproject_depth(depth_dst_b1hw, K_b33).permute(0, 2, 3, 1)  # B,H,W,3
    points_src = transform_points(src_T_dst[:, None], points_dst)
    points_src = torch.cat([points_src[..., :2], torch.relu(points_src[..., 2:3])], dim=-1)
    pixels = project_points(points_src, K_b33[:, None, None])
    grid = normalize_pixel_coordinates(pixels, height, width)
    warped = F.grid_sample(image_src_bchw, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    if min_depth is not None:
        warped = warped.masked_fill(depth_dst_b1hw <= min_depth, 0.0)
    return warped
