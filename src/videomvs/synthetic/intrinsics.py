"""Phone / ScanNet-like pinhole intrinsics at any image size.

Conventions: ``docs/conventions.md`` (pixel centres at integer coordinates, so the image centre of a W×H image is
``((W − 1)/2, (H − 1)/2)``).
"""

from __future__ import annotations

import math

import numpy as np

from videomvs.errors import ConfigError

#: Horizontal field of view range (degrees) of the cameras that the generator draws from.
HFOV_RANGE_DEG: tuple[float, float] = (55.0, 70.0)
#: The wider range of the ``wide_fov`` world option: phones, Kinect and HoloLens (50–90° horizontal).
WIDE_HFOV_RANGE_DEG: tuple[float, float] = (50.0, 90.0)


def intrinsics_from_fov(
    width: int, height: int, hfov_deg: float, *, aspect: float = 1.0, principal_offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """Pinhole matrix of a ``width``×``height`` camera with horizontal field of view ``hfov_deg``.

    The field of view spans the full image width (from the left edge ``u = −0.5`` to the right edge
    ``u = W − 0.5``), so ``fx = (W/2) / tan(hfov/2)``.

    Args:
        width, height: image size in pixels.
        hfov_deg: horizontal field of view in degrees, in (1, 179).
        aspect: ``fy / fx`` (1 for square pixels).
        principal_offset: ``(du, dv)`` pixels added to the image centre ``((W−1)/2, (H−1)/2)``.
    Returns:
        (3, 3) float64 ``K``.
    """
    if width < 1 or height < 1:
        raise ConfigError(f"image size must be positive, got {width}x{height}")
    if not 1.0 < hfov_deg < 179.0:
        raise ConfigError(f"horizontal field of view must be in (1, 179) degrees, got {hfov_deg}")
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fy = fx * aspect
    cx = (width - 1) / 2.0 + principal_offset[0]
    cy = (height - 1) / 2.0 + principal_offset[1]
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def sample_intrinsics(
    rng: np.random.Generator, width: int, height: int, hfov_deg: float | None = None,
    fov_range_deg: tuple[float, float] = HFOV_RANGE_DEG,
) -> np.ndarray:
    """Draw phone-like intrinsics: hfov in :data:`HFOV_RANGE_DEG` (unless given), near-square pixels, principal
    point within ±1.5 % of the image size from the centre.

    Args:
        rng: random generator (consumed identically whether or not ``hfov_deg`` is given).
        width, height: image size in pixels.
        hfov_deg: fixed horizontal field of view in degrees, or None to draw it.
        fov_range_deg: range the field of view is drawn from (default :data:`HFOV_RANGE_DEG`; the world option
            ``wide_fov`` passes :data:`WIDE_HFOV_RANGE_DEG`).
    Returns:
        (3, 3) float64 ``K``.
    """
    drawn_fov = rng.uniform(*fov_range_deg)
    aspect = 1.0 + rng.uniform(-0.004, 0.004)
    offset = (rng.uniform(-0.015, 0.015) * width, rng.uniform(-0.015, 0.015) * height)
    return intrinsics_from_fov(width, height, drawn_fov if hfov_deg is None else hfov_deg, aspect=aspect,
                               principal_offset=offset)


def horizontal_fov_deg(K_33: np.ndarray, width: int) -> float:
    """Horizontal field of view (degrees) of ``K_33`` for an image ``width`` pixels wide (edge to edge)."""
    K_33 = np.asarray(K_33, dtype=np.float64)
    left = math.atan((K_33[0, 2] + 0.5) / K_33[0, 0])
    right = math.atan((width - 0.5 - K_33[0, 2]) / K_33[0, 0])
    return math.degrees(left + right)
