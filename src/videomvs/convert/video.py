"""A video file with poses and intrinsics (``videomvs convert video FILE.mp4 --poses POSES --intrinsics-file K.txt``).

* Frames are decoded with imageio-ffmpeg (the ``viz`` extra; any container/codec its ffmpeg reads, rotation
  metadata applied). Frame ``i`` is taken at time ``i / fps`` (the container's frame rate; constant frame rate is
  assumed) and named ``NNNNNN`` after ``i``.
* ``--poses``, camera-to-world: either a TUM-style trajectory, lines ``timestamp tx ty tz qx qy qz qw`` (quaternion
  scalar part last, ``#`` comments), each frame getting the pose nearest to ``--time-offset + i / fps`` within
  ``--max-time-gap`` (default offset: the trajectory's first timestamp, i.e. the trajectory starts with the
  video); or one row-major 4×4 (16 numbers) per line, line ``i`` for frame ``i`` (``nan`` lines: tracking lost).
  Frames without a pose are skipped and counted. ``--pose-axes opengl`` for poses with ARKit/ARCore/OpenGL camera
  axes (+y up, looking down −z): ``world_T_cam = pose · diag(1, −1, −1, 1)``.
* Intrinsics: ``--intrinsics-file K.txt`` (3×3) or ``--intrinsics FX FY CX CY``, for the decoded frame size.
* ``--frame-skip`` / ``--max-fps`` thin the frames (e.g. ``--max-fps 10`` for a 60 fps capture). No depth.

:func:`open_video`, :func:`video_meta` and :func:`count_video_frames` are the project's video readers (Stray Scanner uses them too).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import numpy as np

from videomvs.convert.capture import FrameThinner, arkit_to_opencv, skipped_note
from videomvs.convert.common import Candidate, ConvertOptions, Frame, SceneSource, frame_name, make_K, read_text_lines
from videomvs.errors import ConfigError, MissingDependencyError, SceneError

OPTION_NAMES = ("poses", "intrinsics_file", "intrinsics", "pose_axes", "time_offset", "max_time_gap", "max_fps")
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")


def _imageio_ffmpeg() -> Any:
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise MissingDependencyError(f'reading video needs imageio-ffmpeg: pip install "videomvs[viz]" [{exc}]') \
            from exc
    return imageio_ffmpeg


def _start(path: Path) -> tuple[Any, dict[str, Any]]:
    """Start imageio-ffmpeg's reader: ``(reader, meta)`` with ``fps`` and the decoded ``size`` checked."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: video file not found")
    reader = _imageio_ffmpeg().read_frames(str(path), pix_fmt="rgb24")
    try:
        meta = dict(next(reader))
    except (OSError, RuntimeError, StopIteration, ValueError) as exc:
        reader.close()
        raise SceneError(f"{path}: not a readable video ({_first_line(exc)})") from None
    w, h = (int(v) for v in meta.get("size", (0, 0)))
    if int(meta.get("rotate", 0) or 0) % 180 == 90:  # ffmpeg applies the rotation metadata when decoding
        w, h = h, w
    fps = float(meta.get("fps") or 0)
    if w < 1 or h < 1 or not fps > 0:
        reader.close()
        raise SceneError(f"{path}: the video reports no frame size or frame rate ({meta.get('size')}, {fps} fps)")
    meta.update(fps=fps, size=(w, h))
    return reader, meta


def video_meta(path: Path) -> dict[str, Any]:
    """``fps`` and decoded ``size`` ``(width, height)`` of a video, without decoding its frames."""
    reader, meta = _start(path)
    reader.close()
    return meta


def open_video(path: Path) -> Iterator[np.ndarray]:
    """Decode a video frame by frame.

    Args:
        path: the video file.

    Returns:
        An iterator of H×W×3 uint8 RGB frames, in order (see :func:`video_meta` for the size and frame rate).
        Decoding errors become a SceneError naming the file; the decoder stops when the iterator is closed.
    """
    reader, meta = _start(path)
    w, h = meta["size"]

    def frames() -> Iterator[np.ndarray]:
        try:
            for data in reader:
                if len(data) != w * h * 3:
                    raise SceneError(f"{path}: decoded a frame of {len(data)} bytes, expected {w}x{h} RGB")
                yield np.frombuffer(data, np.uint8).reshape(h, w, 3).copy()
        except (OSError, RuntimeError) as exc:
            raise SceneError(f"{path}: the video cannot be decoded ({_first_line(exc)})") from None
        finally:
            reader.close()

    return frames()


def count_video_frames(path: Path) -> int:
    """Number of frames in a video (decodes it once with ffmpeg); SceneError naming the file when unreadable."""
    try:
        n, _ = _imageio_ffmpeg().count_frames_and_secs(str(path))
    except (OSError, RuntimeError, ValueError) as exc:
        raise SceneError(f"{path}: not a readable video ({_first_line(exc)})") from None
    if n < 1:
        raise SceneError(f"{path}: the video holds no frame")
    return int(n)


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return lines[-1][:200] if lines else type(exc).__name__


def read_pose_file(path: Path) -> tuple[np.ndarray | None, np.ndarray]:
    """Read ``--poses``: a TUM-style trajectory or one 4×4 per line (chosen by the first data line's 8 or 16 numbers).

    Returns:
        ``(timestamps, world_T_cam)``: (N,) float64 seconds (None for one pose per frame) and (N, 4, 4) poses as
        written (any camera axes; NaN rows for tracking lost).
    """
    from videomvs.convert.tum import read_groundtruth
    from videomvs.data.scene import read_poses

    first = next((line.split() for line in read_text_lines(path) if line.strip() and not line.startswith("#")), None)
    if first is None:
        raise SceneError(f"{path}: holds no poses")
    if len(first) == 8:
        return read_groundtruth(path)
    if len(first) == 16:
        return None, read_poses(path)
    raise SceneError(f"{path}: expected TUM-style lines 'timestamp tx ty tz qx qy qz qw' (8 numbers) or one "
                     f"row-major 4x4 pose per line (16 numbers), found {len(first)} numbers on the first line")


def _intrinsics(options: ConvertOptions, size: tuple[int, int]) -> tuple[np.ndarray, str]:
    from videomvs.data.scene import read_intrinsics

    if options.intrinsics_file is not None and options.intrinsics is not None:
        raise ConfigError("give either --intrinsics-file K.txt or --intrinsics FX FY CX CY, not both")
    if options.intrinsics_file is not None:
        return read_intrinsics(options.intrinsics_file, size), f"{options.intrinsics_file} (for {size[0]}x{size[1]})"
    if options.intrinsics is not None:
        return make_K(*options.intrinsics), f"--intrinsics {' '.join(f'{v:g}' for v in options.intrinsics)}"
    raise ConfigError("format 'video' needs the intrinsics of the video frames: --intrinsics-file K.txt (3x3) or "
                      "--intrinsics FX FY CX CY")


def frame_poses(stamps: np.ndarray | None, poses: np.ndarray, n_frames: int, fps: float,
                options: ConvertOptions) -> list[np.ndarray | None]:
    """The OpenCV-axes camera-to-world pose of each video frame, None where it has none.

    Args:
        stamps: (N,) trajectory timestamps, or None for one pose per frame.
        poses: (N, 4, 4) poses as read, in ``options.pose_axes`` camera axes.
        n_frames: frames in the video.
        fps: its frame rate (frame i is at ``i / fps`` seconds).
        options: ``time_offset``, ``max_time_gap``, ``pose_axes``.
    """
    from videomvs.convert.tum import nearest

    picked: list[np.ndarray | None] = []
    order = np.argsort(stamps, kind="stable") if stamps is not None else None
    offset = options.time_offset if options.time_offset is not None else (
        float(stamps.min()) if stamps is not None else 0.0)
    for i in range(n_frames):
        if stamps is None:
            pose = poses[i] if i < len(poses) else None
        else:
            j, gap = nearest(stamps[order], offset + i / fps)
            pose = poses[order[j]] if gap <= options.max_time_gap else None
        if pose is not None and not np.all(np.isfinite(pose)):
            pose = None
        if pose is not None and options.pose_axes == "opengl":
            pose = arkit_to_opencv(pose)
        picked.append(pose)
    return picked


def _open(path: Path, options: ConvertOptions) -> SceneSource:
    if options.poses is None:
        raise ConfigError("format 'video' needs the camera poses: --poses FILE (TUM-style trajectory or one 4x4 "
                          "per line)")
    n_frames = count_video_frames(path)
    meta = video_meta(path)
    fps, size = meta["fps"], meta["size"]
    K, k_source = _intrinsics(options, size)
    stamps, poses = read_pose_file(options.poses)
    picked = frame_poses(stamps, poses, n_frames, fps, options)
    no_pose = sum(p is None for p in picked)
    if no_pose == n_frames:
        raise SceneError(f"{options.poses}: no video frame of {path} got a pose (check --time-offset, "
                         f"--max-time-gap {options.max_time_gap} s and the trajectory's time range)")
    notes = skipped_note(no_pose, "have no pose" + ("" if stamps is None else
                                                   f" within {options.max_time_gap} s"))
    if stamps is None and len(poses) > n_frames:
        notes.append(f"{options.poses} has {len(poses)} poses for {n_frames} video frames; the extra ones are unused")

    def frames(skip: int) -> Iterator[Frame]:
        thinner = FrameThinner(skip, options.max_fps)
        for i, image in enumerate(open_video(path)):
            if i < len(picked) and picked[i] is not None and thinner.keep(i, i / fps):
                yield Frame(frame_name(i), image, None, picked[i])

    info = {
        "intrinsics_source": k_source,
        "video": {"fps": fps, "size": list(size), "frames": n_frames},
        "poses": str(Path(options.poses).resolve()),
        "pose_format": "one 4x4 per frame" if stamps is None else "TUM trajectory matched to i / fps + offset",
        "axes": "as given (OpenCV)" if options.pose_axes == "opencv" else "poses · diag(1, -1, -1, 1) (OpenGL axes)",
        "frames_without_pose": no_pose,
        "notes": notes,
    }
    return SceneSource(name=path.stem, source=path, K_33=K, image_size=size, has_depth=False, num_frames=n_frames,
                       frames=frames, info=info)


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is one video file; its stem names the scene, written to OUT."""
    src = Path(src)
    if not src.is_file():
        raise SceneError(f"{src}: no such video file")
    return [Candidate(src.stem, src, lambda: _open(src, options))]
