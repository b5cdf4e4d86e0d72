"""mp4 output with imageio-ffmpeg (H.264, yuv420p).

yuv420p needs even frame sizes: frames are padded (never resized) to even width and height with the padding
colour. The file is written under a temporary name and renamed when the writer closes without error.
"""

from __future__ import annotations

import os
from pathlib import Path
from types import TracebackType
from typing import Iterable

import numpy as np

from videomvs.errors import MissingDependencyError
from videomvs.io_utils import atomic_path


def pad_to_even(frame: np.ndarray, fill: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Pad an H×W×3 uint8 frame at the bottom/right to even H and W. Returns a (possibly identical) array."""
    h, w = frame.shape[:2]
    ph, pw = h % 2, w % 2
    if not (ph or pw):
        return frame
    out = np.empty((h + ph, w + pw, 3), dtype=np.uint8)
    out[:] = fill
    out[:h, :w] = frame
    return out


class Mp4Writer:
    """Context manager writing RGB frames to an H.264 mp4.

    Args:
        path: output ``.mp4`` file (written atomically).
        fps: frames per second.
        quality: imageio-ffmpeg quality, 0 (worst) … 10 (best).

    All frames must have the size of the first one (after padding to even dimensions).
    """

    def __init__(self, path: str | os.PathLike, fps: float = 10.0, quality: float = 8.0) -> None:
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401  (the FFMPEG plugin needs it)
        except ImportError as exc:
            raise MissingDependencyError(
                f'writing video needs imageio and imageio-ffmpeg: pip install "videomvs[viz]" [{exc}]') from exc
        self._imageio = imageio
        self.path = Path(path)
        self.fps = float(fps)
        self.quality = float(quality)
        self.n_frames = 0
        self.size_wh: tuple[int, int] | None = None
        self._ctx = None
        self._writer = None

    def __enter__(self) -> "Mp4Writer":
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        self._writer = self._imageio.get_writer(
            str(tmp), format="FFMPEG", mode="I", fps=self.fps, codec="libx264", quality=self.quality,
            pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error",
        )
        return self

    def append(self, frame_rgb: np.ndarray) -> None:
        """Add one H×W×3 uint8 RGB frame."""
        frame = np.asarray(frame_rgb)
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"frames must be H×W×3 uint8 RGB, got shape {frame.shape} dtype {frame.dtype}")
        frame = pad_to_even(frame)
        size = (frame.shape[1], frame.shape[0])
        if self.size_wh is None:
            self.size_wh = size
        elif size != self.size_wh:
            raise ValueError(f"frame {self.n_frames} is {size[0]}×{size[1]}, but the video is "
                             f"{self.size_wh[0]}×{self.size_wh[1]}")
        if self._writer is None:
            raise RuntimeError("Mp4Writer.append needs the writer opened: use it as a context manager (with ...)")
        self._writer.append_data(np.ascontiguousarray(frame))
        self.n_frames += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._writer is None or self._ctx is None:
            raise RuntimeError("Mp4Writer was not entered as a context manager")
        try:
            self._writer.close()
        except Exception:
            if exc_type is None:
                raise
        if exc_type is None and self.n_frames == 0:
            err = ValueError(f"{self.path}: no frames were written")
            self._ctx.__exit__(ValueError, err, None)
            raise err
        self._ctx.__exit__(exc_type, exc, tb)


def write_mp4(path: str | os.PathLike, frames: Iterable[np.ndarray], fps: float = 10.0) -> int:
    """Write RGB frames to an H.264 mp4 atomically. Returns the number of frames written."""
    with Mp4Writer(path, fps=fps) as writer:
        for frame in frames:
            writer.append(frame)
    return writer.n_frames
