"""The scene layout: its names and the helpers its writers share.

::

    SCENE/
      images/*.png|jpg|jpeg   colour images; frame order = sorted file names
      depth/*.png             optional, uint16 millimetres, same stems as the images
      poses.txt               one row-major 4×4 camera-to-world pose (world_T_cam) per line
      K.txt                   3×3 pinhole intrinsics of the (undistorted) images

Read by :func:`videomvs.data.scene.load_scene`; written by :mod:`videomvs.convert.common` (``videomvs convert``)
and :mod:`videomvs.synthetic.writer` (``videomvs synth``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from videomvs.io_utils import write_text_atomic

IMAGES_DIR = "images"
"""Colour images (8-bit PNG or JPEG); the frame order is the sorted file names."""
DEPTH_DIR = "depth"
"""Optional depth maps, same stems as the images."""
POSES_FILE = "poses.txt"
"""One row-major 4×4 camera-to-world pose (``world_T_cam``) per line."""
K_FILE = "K.txt"
"""The 3×3 pinhole intrinsics of the images."""

IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")
"""Accepted colour-image file suffixes (case-insensitive)."""

DEPTH_SUFFIX = ".png"
"""Depth maps are 16-bit PNGs in millimetres."""

MAX_DEPTH_MM = 65535
"""Largest depth (mm) a uint16 depth PNG holds; deeper pixels are written as 0 (no value)."""


def metres_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Float metres to uint16 millimetres, rounded; NaN/inf/negative/too-far (> 65.535 m) become 0.

    Args:
        depth_m: float depth in metres, any shape (e.g. H×W).
    Returns:
        The same shape as uint16 millimetres (0 = no value).
    """
    depth_m = np.asarray(depth_m, dtype=np.float64)
    mm = np.round(depth_m * 1000.0)
    mm[~np.isfinite(mm) | (mm < 0) | (mm > MAX_DEPTH_MM)] = 0
    return mm.astype(np.uint16)


def number_e18(value: float) -> str:
    """``%.18e``, as ``numpy.savetxt`` writes the real data (``videomvs synth``'s numbers)."""
    return f"{value:.18e}"


def number_g17(value: float) -> str:
    """The shortest exact ``%.17g``, ``nan`` for any non-finite value (``videomvs convert``'s numbers)."""
    return "nan" if not math.isfinite(value) else f"{value:.17g}"


def rows_text(rows: Iterable, number: Callable[[float], str] = number_e18) -> str:
    """One line per row (each flattened), its float64 numbers written by ``number`` and separated by spaces.

    Args:
        rows: e.g. (N, 4, 4) poses (one 16-number line each) or a (3, 3) K.
        number: formats one number (:func:`number_e18` or :func:`number_g17`).
    Returns:
        The text, every line ending in a newline.
    """
    return "".join(" ".join(number(v) for v in np.asarray(row, dtype=np.float64).ravel()) + "\n" for row in rows)


def write_poses_and_K(folder: Path, world_T_cam: Iterable, K_33: np.ndarray,
                      number: Callable[[float], str] = number_e18) -> None:
    """Write ``folder/poses.txt`` and ``folder/K.txt`` (atomically, each).

    Args:
        folder: the scene folder (or the temporary folder it is written into).
        world_T_cam: N camera-to-world poses, each 4×4 or 16 numbers.
        K_33: the 3×3 intrinsics.
        number: formats one number (:func:`number_e18` or :func:`number_g17`).
    """
    write_text_atomic(Path(folder) / POSES_FILE, rows_text(world_T_cam, number))
    write_text_atomic(Path(folder) / K_FILE, rows_text(K_33, number))
