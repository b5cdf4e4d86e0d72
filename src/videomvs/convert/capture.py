"""What the phone-capture converters share: ARKit camera axes, LiDAR confidence, depth alignment, frame thinning.

* **Axes.** ARKit (and ARCore, and OpenGL) cameras have +x right, +y up and look down −z; the project's cameras
  (``docs/conventions.md``) are OpenCV: +x right, +y down, looking along +z. A camera-to-world pose in ARKit axes
  becomes ``world_T_cam = world_T_cam_arkit · diag(1, −1, −1, 1)`` (the camera's y and z axes flip; the world
  frame is kept as the app wrote it). It is the same flip as nerfstudio's OpenGL poses, so the one implementation
  is :func:`videomvs.convert.nerfstudio.opengl_to_opencv`.
* **Confidence.** ARKit rates every LiDAR depth pixel 0 (low), 1 (medium) or 2 (high); pixels below
  ``--min-confidence`` (default 1) become 0 (no value).
* **Alignment.** Phone depth is a low-resolution map (256×192) of the colour camera's field of view: it is resized
  to the colour image with nearest neighbour (never mixing valid and missing depth), after the confidence mask.
* **Thinning.** ``--frame-skip K`` keeps source frames 0, K, 2K, ...; ``--max-fps F`` then keeps a frame only when
  at least ``1/F`` seconds of capture time passed since the last kept one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from videomvs.convert.common import fit_depth
from videomvs.convert.nerfstudio import opengl_to_opencv
from videomvs.errors import SceneError

CONFIDENCE_NAMES = ("low", "medium", "high")


def arkit_to_opencv(world_T_cam_arkit: np.ndarray) -> np.ndarray:
    """Camera-to-world pose with ARKit camera axes (+y up, looking down −z) → OpenCV axes (+y down, +z forward).

    Args:
        world_T_cam_arkit: (4, 4) camera-to-world pose, ARKit/OpenGL camera axes.

    Returns:
        (4, 4) float64 camera-to-world pose, OpenCV camera axes (same world frame).
    """
    return opengl_to_opencv(world_T_cam_arkit)


def mask_by_confidence(depth_mm: np.ndarray, confidence: np.ndarray | None, min_confidence: int,
                       where: str) -> np.ndarray:
    """Depth with the pixels of confidence below ``min_confidence`` set to 0 (no value).

    Args:
        depth_mm: (h, w) uint16 millimetres at the depth sensor's resolution.
        confidence: (h', w') integer confidence 0/1/2 (resized with nearest neighbour when its size differs), or
            None (nothing is dropped).
        min_confidence: 0, 1 or 2.
        where: the confidence file, named in errors.

    Returns:
        (h, w) uint16 millimetres.
    """
    if confidence is None or min_confidence <= 0:
        return depth_mm
    confidence = np.asarray(confidence)
    if confidence.ndim != 2 or not np.issubdtype(confidence.dtype, np.integer):
        raise SceneError(f"{where}: a confidence map must be a single-channel integer image, found "
                         f"{confidence.dtype} {confidence.shape}")
    if int(confidence.max(initial=0)) > 2:
        raise SceneError(f"{where}: confidence values must be 0, 1 or 2 (ARKit's low/medium/high), found "
                         f"{int(confidence.max())}")
    confidence = fit_depth(confidence.astype(np.uint8), (depth_mm.shape[1], depth_mm.shape[0]))
    return np.where(confidence >= min_confidence, depth_mm, 0).astype(np.uint16)


def aligned_depth(depth_mm: np.ndarray, confidence: np.ndarray | None, image_size: tuple[int, int],
                  min_confidence: int, where: str) -> np.ndarray:
    """Confidence-masked phone depth resized (nearest) to the colour image.

    Args:
        depth_mm: (h, w) uint16 millimetres at the depth sensor's resolution.
        confidence: (h, w) confidence 0/1/2 or None.
        image_size: ``(width, height)`` of the colour image.
        min_confidence: lowest confidence kept.
        where: file named in errors.

    Returns:
        (H, W) uint16 millimetres aligned to the colour image.
    """
    if depth_mm.ndim != 2 or depth_mm.dtype != np.uint16:
        raise SceneError(f"{where}: depth must be a single-channel uint16 map, found {depth_mm.dtype} "
                         f"{depth_mm.shape}")
    dw, dh = depth_mm.shape[1], depth_mm.shape[0]
    w, h = image_size
    if abs(dw / dh - w / h) > 0.02 * (w / h):
        raise SceneError(f"{where}: depth is {dw}x{dh} but the colour image is {w}x{h}: another aspect ratio, so "
                         "the depth does not cover the colour image's field of view")
    return fit_depth(mask_by_confidence(depth_mm, confidence, min_confidence, where), image_size)


class FrameThinner:
    """``--frame-skip`` and ``--max-fps`` for frames that arrive one by one (a video decoder).

    Args:
        frame_skip: keep source indices divisible by it.
        max_fps: keep a frame only when ``1/max_fps`` seconds of capture time passed since the last kept one
            (None: no limit).
    """

    def __init__(self, frame_skip: int, max_fps: float | None) -> None:
        self.frame_skip = frame_skip
        self.max_fps = max_fps
        self._last: float | None = None

    def keep(self, index: int, time: float | None) -> bool:
        """Whether source frame ``index`` captured at ``time`` seconds is kept (call in capture order)."""
        if index % self.frame_skip:
            return False
        if self.max_fps is not None:
            if time is None:
                raise SceneError("--max-fps needs frame times, which this capture does not record")
            if self._last is not None and time - self._last < (1.0 / self.max_fps) * (1 - 1e-6):
                return False
            self._last = float(time)
        return True


def keep_frames(indices: Sequence[int], times: Sequence[float] | None, frame_skip: int,
                max_fps: float | None) -> list[int]:
    """The positions (into ``indices``) of the frames that ``--frame-skip`` and ``--max-fps`` keep.

    Args:
        indices: source frame indices (the numbers frame names carry), in capture order.
        times: capture time of each frame in seconds (needed with ``max_fps``), or None.
        frame_skip: keep source indices divisible by it.
        max_fps: at most this many frames per second of capture time (None: all).

    Returns:
        Positions of the kept frames, in order.
    """
    thinner = FrameThinner(frame_skip, max_fps)
    return [pos for pos, index in enumerate(indices)
            if thinner.keep(index, None if times is None else float(times[pos]))]


def skipped_note(count: int, what: str) -> list[str]:
    """``["N frame(s) WHAT and are skipped"]`` when ``count`` > 0, else ``[]`` (for ``SceneSource.info['notes']``)."""
    return [f"{count} frame(s) {what} and are skipped"] if count else []


def require_file(path: Path, what: str) -> Path:
    """``path`` when it is a file; SceneError naming it (and what it should hold) otherwise."""
    if not Path(path).is_file():
        raise SceneError(f"{path}: file not found ({what})")
    return Path(path)


def confidence_note(min_confidence: int) -> str:
    """A sentence for ``conversion.json``: which LiDAR confidence levels were kept."""
    if min_confidence <= 0:
        return "all LiDAR depth kept (--min-confidence 0)"
    kept = "/".join(CONFIDENCE_NAMES[min_confidence:])
    return f"LiDAR depth of confidence {kept} kept, lower set to 0 (--min-confidence {min_confidence})"


def read_json(path: Path, what: str) -> object:
    """Parse a JSON file; SceneError naming the file when it is missing, unreadable or not valid JSON."""
    import json

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found ({what})") from None
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not valid JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except ValueError as exc:
        raise SceneError(f"{path}: not valid JSON ({exc})") from None


def numbers(value: object, count: int, where: str, key: str, finite: bool = True) -> np.ndarray:
    """``value`` as ``count`` float64 numbers (a flat or nested JSON list), finite unless ``finite`` is False;
    SceneError naming ``where`` and ``key`` otherwise."""
    try:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(f"{where}: {key!r} must be a list of {count} numbers") from None
    if array.size != count:
        raise SceneError(f"{where}: {key!r} must hold {count} numbers, found {array.size}")
    if finite and not np.all(np.isfinite(array)):
        raise SceneError(f"{where}: {key!r} holds NaN or inf")
    return array
