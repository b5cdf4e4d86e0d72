"""``PRED_DIR/predictions.npz``, the file ``videomvs predict SCENE --out PRED_DIR`` writes: its writer and reader.

``PRED_DIR/predictions.npz`` holds ``names`` (P image file names), ``depth`` (P×H×W float32 metres at network
resolution), ``K`` (3×3 intrinsics at that resolution) and ``world_T_cam`` (P×4×4 camera-to-world poses).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from videomvs.errors import VideomvsError

if TYPE_CHECKING:
    from videomvs.outputs import RawArray

PREDICTIONS_FILE = "predictions.npz"


class PredictionsError(VideomvsError):
    """A prediction folder or its ``predictions.npz`` is missing or malformed."""


@dataclass(frozen=True, eq=False)
class Predictions:
    """Predicted depth maps of one scene.

    Attributes:
        names: P image file names (keys into the scene's ``names``).
        depth: P×H×W float32 depth in metres (0 = no value).
        K: 3×3 float64 intrinsics at the depth maps' resolution.
        world_T_cam: P×4×4 float64 camera-to-world poses used for the predictions.
        crop_xy: pixels ``videomvs predict --crop`` removed on the left/right and top/bottom of the original
            images ((0, 0) without crop): the predictions cover that centre region.
    """

    names: list[str]
    depth: np.ndarray
    K: np.ndarray
    world_T_cam: np.ndarray
    crop_xy: tuple[int, int] = (0, 0)

    def __len__(self) -> int:
        return len(self.names)


def predictions_path(pred_dir: str | os.PathLike) -> Path:
    """``PRED_DIR/predictions.npz``."""
    return Path(pred_dir) / PREDICTIONS_FILE


def write_predictions(pred_dir: str | os.PathLike, *, names: Sequence[str], depth: np.ndarray | RawArray,
                      K: np.ndarray, world_T_cam: Sequence, frame_index: Sequence[int], crop_xy: tuple[int, int],
                      measurement_index: Sequence[Sequence[int]]) -> Path:
    """Write ``PRED_DIR/predictions.npz`` (not atomic: write into :func:`videomvs.outputs.output_folder`).

    Args:
        pred_dir: the folder to write into.
        names: P image file names.
        depth: P×H×W float32 metres at network resolution; a :class:`~videomvs.outputs.RawArray` is copied from
            its file in chunks, never loaded whole.
        K: 3×3 intrinsics at the depth maps' resolution (stored as float32).
        world_T_cam: P camera-to-world poses, each 4×4 or 16 numbers (stored as P×4×4 float64).
        frame_index: P indices of the keyframes in the scene.
        crop_xy: pixels ``--crop`` removed on the left/right and top/bottom.
        measurement_index: P rows of measurement frame indices (−1 padded, all of the same length).
    Returns:
        The written file.
    """
    from videomvs.outputs import save_npz_streamed

    p = len(names)
    path = predictions_path(pred_dir)
    save_npz_streamed(path, {
        "names": np.array(names, dtype=str),
        "depth": depth,
        "K": K.astype(np.float32),
        "world_T_cam": np.array(world_T_cam, dtype=np.float64).reshape(p, 4, 4),
        "frame_index": np.array(frame_index, dtype=np.int64),
        "crop_xy": np.array(crop_xy, dtype=np.int64),
        "measurement_index": np.array(measurement_index, dtype=np.int64).reshape(p, -1),
    })
    return path


def load_predictions(pred_dir: str | os.PathLike) -> Predictions:
    """Load and validate ``PRED_DIR/predictions.npz``.

    Raises:
        PredictionsError: naming the file and the missing or malformed array.
    """
    path = predictions_path(pred_dir)
    if not Path(pred_dir).is_dir():
        raise PredictionsError(f"{pred_dir}: prediction folder does not exist (write it with 'videomvs predict')")
    if not path.is_file():
        raise PredictionsError(f"{path}: predictions file does not exist (write it with 'videomvs predict SCENE --out DIR')")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in ("names", "depth", "K", "world_T_cam") if k not in npz.files]
            if missing:
                raise PredictionsError(f"{path}: missing array(s) {', '.join(missing)} "
                                       "(expected names, depth, K, world_T_cam)")
            names, depth, K, poses = npz["names"], npz["depth"], npz["K"], npz["world_T_cam"]
            crop = npz["crop_xy"] if "crop_xy" in npz.files else np.zeros(2, np.int64)
    except PredictionsError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise PredictionsError(f"{path}: not a readable .npz file ({exc})") from None
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise PredictionsError(f"{path}: 'names' must be a 1-D string array, got shape {names.shape} "
                               f"dtype {names.dtype}")
    p = len(names)
    if depth.ndim != 3 or depth.shape[0] != p or depth.dtype.kind != "f":
        raise PredictionsError(f"{path}: 'depth' must be a {p}×H×W float array (one map per name), "
                               f"got shape {depth.shape} dtype {depth.dtype}")
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise PredictionsError(f"{path}: 'K' must be a finite 3×3 matrix with positive focal lengths, "
                               f"got shape {K.shape}")
    if poses.shape != (p, 4, 4):
        raise PredictionsError(f"{path}: 'world_T_cam' must be {p}×4×4, got shape {poses.shape}")
    if p == 0:
        raise PredictionsError(f"{path}: holds no predictions")
    return Predictions(
        names=[n.decode() if isinstance(n, bytes) else str(n) for n in names],
        depth=np.asarray(depth, dtype=np.float32),
        K=np.asarray(K, dtype=np.float64),
        world_T_cam=np.asarray(poses, dtype=np.float64),
        crop_xy=(int(crop[0]), int(crop[1])),
    )
