"""Rigid poses: inversion, relative poses and the DeepVideoMVS pose distance.

Conventions: ``docs/conventions.md`` (``world_T_cam`` is camera-to-world, OpenCV axes).
"""

from __future__ import annotations

import torch

from videomvs.geometry._checks import check_shape


def invert_pose(T_b44: torch.Tensor) -> torch.Tensor:
    """Invert 4×4 transforms with ``torch.inverse`` (as the official code, so results match bit for bit).

    Args:
        T_b44: (..., 4, 4) transforms.
    Returns:
        (..., 4, 4) inverses.
    """
    check_shape(T_b44, "T_b44", ["*", 4, 4])
    return torch.inverse(T_b44)


def relative_pose(world_T_a: torch.Tensor, world_T_b: torch.Tensor) -> torch.Tensor:
    """``a_T_b = inv(world_T_a) @ world_T_b``: maps points of camera b into camera a.

    Args:
        world_T_a: (B, 4, 4) camera-to-world pose of camera a.
        world_T_b: (B, 4, 4) camera-to-world pose of camera b.
    Returns:
        (B, 4, 4) ``a_T_b``.
    """
    check_shape(world_T_a, "world_T_a", ["B", 4, 4])
    check_shape(world_T_b, "world_T_b", ["B", 4, 4])
    return torch.bmm(torch.inverse(world_T_a), world_T_b)


def pose_distance(
    world_T_a: torch.Tensor, world_T_b: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """DeepVideoMVS pose distance ``sqrt(|t|² + 2/3·tr(I − R))`` between two camera poses.

    With ``rel = inv(world_T_a) @ world_T_b`` = (R, t):
    ``t_measure = |t|``, ``R_measure = sqrt(2·(1 − min(3, tr R)/3))`` (= sqrt(2/3·tr(I − R)), the trace clamped
    at 3 as the official code does against rounding), ``combined = sqrt(t_measure² + R_measure²)``.

    Args:
        world_T_a: (..., 4, 4) camera-to-world pose.
        world_T_b: (..., 4, 4) camera-to-world pose.
    Returns:
        ``(combined, R_measure, t_measure)``, each of shape (...).
    """
    check_shape(world_T_a, "world_T_a", ["*", 4, 4])
    check_shape(world_T_b, "world_T_b", ["*", 4, 4])
    rel = torch.inverse(world_T_a) @ world_T_b
    R = rel[..., :3, :3]
    t = rel[..., :3, 3]
    trace = R.diagonal(dim1=-2, dim2=-1).sum(-1).clamp(max=3.0)
    R_measure = torch.sqrt(2.0 * (1.0 - trace / 3.0))
    t_measure = torch.linalg.norm(t, dim=-1)
    combined = torch.sqrt(t_measure**2 + R_measure**2)
    return combined, R_measure, t_measure
