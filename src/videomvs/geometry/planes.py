"""Depth hypotheses of the plane sweep. Conventions: ``docs/conventions.md``."""

from __future__ import annotations

import torch


def depth_planes(
    n_planes: int = 64,
    min_depth: float = 0.25,
    max_depth: float = 20.0,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Plane depths uniform in inverse depth, as the official cost volume: plane 0 is ``max_depth``.

    ``depth_i = 1 / (1/max_depth + i · (1/min_depth − 1/max_depth) / (n_planes − 1))``, computed in Python
    float64 then cast (the official code divides by a Python float per plane).

    Args:
        n_planes: number of planes D (≥ 2).
        min_depth: nearest plane in metres (plane D − 1).
        max_depth: farthest plane in metres (plane 0).
    Returns:
        (D,) tensor of depths in metres, decreasing.
    """
    if n_planes < 2:
        raise ValueError(f"n_planes must be >= 2, got {n_planes}")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    base = 1.0 / max_depth
    step = (1.0 / min_depth - 1.0 / max_depth) / (n_planes - 1)
    values = [1.0 / (base + i * step) for i in range(n_planes)]
    return torch.tensor(values, dtype=dtype, device=device)
