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

import numpy as np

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
