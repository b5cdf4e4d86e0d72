"""Pinhole camera operations: pixel grids, back-projection, rigid transforms, projection.

Conventions: ``docs/conventions.md`` — OpenCV axes (+x right, +y down, +z forward), pixel centres at integer
coordinates, depth = camera z in metres. The operation order follows kornia (which the official implementation
calls), e.g. ``x = (u − cx) / fx · depth`` and the homogeneous division ``p · (1 / (z + 1e-8))`` guarded for
``|z| ≤ 1e-8``, so that rounding-sensitive steps downstream (the z-buffer) take the same decisions.
"""

from __future__ import annotations

import torch

from videomvs.geometry._checks import check_same, check_shape

EPS = 1e-8


def scale_intrinsics(K_b33: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Scale intrinsics for an image resized by (sx, sy): first row by sx, second by sy (no half-pixel shift).

    Args:
        K_b33: (..., 3, 3) intrinsics.
        sx: horizontal factor (new width / old width).
        sy: vertical factor (new height / old height).
    Returns:
        (..., 3, 3) scaled copy.
    """
    check_shape(K_b33, "K_b33", ["*", 3, 3])
    K = K_b33.clone()
    K[..., 0, :] = K[..., 0, :] * sx
    K[..., 1, :] = K[..., 1, :] * sy
    return K


def pixel_grid(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """Pixel-centre coordinates ``(u, v)`` with ``u = 0 … W−1``, ``v = 0 … H−1``.

    Returns:
        (1, H, W, 2) tensor; ``[..., 0]`` is u (column), ``[..., 1]`` is v (row).
    """
    xs = torch.linspace(0, width - 1, width, dtype=dtype, device=device)
    ys = torch.linspace(0, height - 1, height, dtype=dtype, device=device)
    v, u = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([u, v], dim=-1).unsqueeze(0)


def convert_points_from_homogeneous(points: torch.Tensor, eps: float = EPS) -> torch.Tensor:
    """Euclidean points from homogeneous ones: ``p[..., :-1] · 1/(w + eps)``, and ``· 1`` where ``|w| ≤ eps``.

    Args:
        points: (..., D + 1) homogeneous points.
    Returns:
        (..., D) points.
    """
    w = points[..., -1:]
    scale = torch.where(torch.abs(w) > eps, 1.0 / (w + eps), torch.ones_like(w))
    return scale * points[..., :-1]


def backproject_depth(depth_b1hw: torch.Tensor, K_b33: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to its 3-D point in the camera frame: ``((u − cx)/fx · d, (v − cy)/fy · d, d)``.

    Args:
        depth_b1hw: (B, 1, H, W) depth in metres (camera z).
        K_b33: (B, 3, 3) intrinsics at the depth map's resolution.
    Returns:
        (B, 3, H, W) camera-frame points.
    """
    check_shape(depth_b1hw, "depth_b1hw", ["B", 1, "H", "W"])
    check_shape(K_b33, "K_b33", [depth_b1hw.shape[0], 3, 3])
    check_same(depth_b1hw, (K_b33, "K_b33"))
    _, _, height, width = depth_b1hw.shape
    uv = pixel_grid(height, width, dtype=depth_b1hw.dtype, device=depth_b1hw.device)  # 1,H,W,2
    K = K_b33[:, None, None]  # B,1,1,3,3
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    x = (uv[..., 0] - cx) / fx
    y = (uv[..., 1] - cy) / fy
    rays = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # B,H,W,3
    points = rays * depth_b1hw.permute(0, 2, 3, 1)
    return points.permute(0, 3, 1, 2)


def transform_points(dst_T_src: torch.Tensor, points_src: torch.Tensor) -> torch.Tensor:
    """Apply a 4×4 transform to points: homogeneous product then the guarded division (kornia semantics).

    Args:
        dst_T_src: (B, 4, 4) or (B, 1, 4, 4) transforms.
        points_src: (B, N, 3) or (B, H, W, 3) points in the source frame.
    Returns:
        Points in the destination frame, same shape as ``points_src``.

    Note:
        As in kornia (and so in the official implementation) the result is divided by ``w + 1e-8`` with w = 1:
        exact in float32, but a relative scale of 1 − 1e-8 in float64. It is kept so that float64 runs match the
        official float64 reference.
    """
    check_shape(points_src, "points_src", ["*", 3])
    check_same(points_src, (dst_T_src, "dst_T_src"))
    T = dst_T_src.reshape(-1, 4, 4)
    if T.shape[0] != points_src.shape[0]:
        raise ValueError(f"batch mismatch: {T.shape[0]} transforms for {points_src.shape[0]} point sets")
    shape = points_src.shape
    pts = points_src.reshape(-1, shape[-2], 3)
    T = torch.repeat_interleave(T, repeats=pts.shape[0] // T.shape[0], dim=0)
    pts_h = torch.nn.functional.pad(pts, [0, 1], "constant", 1.0)
    out_h = torch.bmm(pts_h, T.permute(0, 2, 1))
    return convert_points_from_homogeneous(out_h).reshape(shape)


def project_points(points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project camera-frame points to pixels: ``u = x/z · fx + cx``, ``v = y/z · fy + cy``.

    Args:
        points: (..., 3) camera-frame points.
        K: intrinsics broadcastable to the points' leading dims, shape (..., 3, 3) (e.g. (B, 1, 3, 3) for
            (B, N, 3) points).
    Returns:
        (..., 2) pixel coordinates (u, v).
    """
    check_shape(points, "points", ["*", 3])
    check_shape(K, "K", ["*", 3, 3])
    xy = convert_points_from_homogeneous(points)
    u = xy[..., 0] * K[..., 0, 0] + K[..., 0, 2]
    v = xy[..., 1] * K[..., 1, 1] + K[..., 1, 2]
    return torch.stack([u, v], dim=-1)


def normalize_pixel_coordinates(pixels: torch.Tensor, height: int, width: int, eps: float = EPS) -> torch.Tensor:
    """Map pixel coordinates to [−1, 1] for ``grid_sample(align_corners=True)``: ``u·2/(W−1) − 1``.

    Args:
        pixels: (..., 2) pixel coordinates (u, v).
    Returns:
        (..., 2) normalised coordinates.
    """
    check_shape(pixels, "pixels", ["*", 2])
    hw = torch.tensor([width, height], dtype=pixels.dtype, device=pixels.device)
    factor = torch.tensor(2.0, dtype=pixels.dtype, device=pixels.device) / (hw - 1).clamp(eps)
    return factor * pixels - 1
