"""Stray Scanner (iOS) recording folder: ``rgb.mp4``, ``depth/``, ``confidence/``, ``odometry.csv``, ``camera_matrix.csv``.

* ``odometry.csv``: a header line, then ``timestamp, frame, x, y, z, qx, qy, qz, qw`` per frame (newer versions
  append ``fx, fy, cx, cy`` and more; older ones wrote only ``x … qw`` without a header). ``x y z`` is the camera
  position and ``qx qy qz qw`` (scalar part last) the camera-to-world rotation: the app writes ARKit's camera
  transform multiplied by a 180° rotation about the camera's x axis, so the camera axes are already OpenCV's
  (+y down, +z forward) and the pose is used as it is; the world frame is ARKit's (+y up).
* ``camera_matrix.csv``: 3 comma-separated rows, the K of the full video frame (per-frame ``fx fy cx cy`` columns
  of ``odometry.csv`` are used instead when present).
* ``rgb.mp4``: the colour video; video frame ``i`` is odometry frame ``i``. Rows without a video frame, or with a
  ``nan`` pose (the no-LiDAR "low-res depth" mode), are skipped and counted.
* ``depth/NNNNNN.png``: uint16 millimetres, 256×192 (``.npy`` in old versions), resized (nearest) to the video
  frame; ``confidence/NNNNNN.png``: ARKit confidence 0/1/2, pixels below ``--min-confidence`` dropped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.capture import FrameThinner, aligned_depth, confidence_note, require_file, skipped_note
from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    common_intrinsics,
    depth_file_to_mm,
    frame_name,
    make_K,
    parse_floats,
    pose_from_rt,
    read_depth_raw,
    read_text_lines,
    rotation_from_quaternion,
)
from videomvs.convert.video import count_video_frames, open_video, video_meta
from videomvs.errors import SceneError

OPTION_NAMES = ("min_confidence", "max_fps")
POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


@dataclass
class _Row:
    """One odometry row: frame number, time (or None), camera-to-world pose (OpenCV axes), fx fy cx cy or None."""

    frame: int
    time: float | None
    world_T_cam: np.ndarray | None
    fxfycxcy: tuple[float, float, float, float] | None


def read_odometry(path: Path) -> list[_Row]:
    """Parse ``odometry.csv`` (with or without the header line); SceneError naming the file and line."""
    lines = [(i, line) for i, line in enumerate(read_text_lines(path), 1) if line.strip()]
    if not lines:
        raise SceneError(f"{path}: holds no poses")
    first = [t.strip() for t in lines[0][1].split(",")]
    header = None if _is_number(first[0]) else first
    if header is not None:
        lines = lines[1:]
        missing = [c for c in POSE_COLUMNS if c not in header]
        if missing:
            raise SceneError(f"{path}:1: the header lacks the column(s) {missing} (expected timestamp, frame, x, y, "
                             "z, qx, qy, qz, qw)")
    columns = header or list(POSE_COLUMNS)
    rows = []
    for k, (i, line) in enumerate(lines):
        tokens = [t.strip() for t in line.split(",")]
        if len(tokens) < len(columns):
            raise SceneError(f"{path}:{i}: expected {len(columns)} comma-separated values, found {len(tokens)}")
        value = dict(zip(columns, tokens))
        rows.append(_row(value, k, f"{path}:{i}"))
    return rows


def read_camera_matrix(path: Path) -> np.ndarray:
    """``camera_matrix.csv``: 3 rows of 3 comma-separated numbers; SceneError naming the file and line."""
    rows = [(i, line) for i, line in enumerate(read_text_lines(path), 1) if line.strip()]
    if len(rows) != 3:
        raise SceneError(f"{path}: expected 3 rows (a 3x3 K), found {len(rows)}")
    return np.array([parse_floats(line.replace(",", " ").split(), f"{path}:{i}", 3) for i, line in rows])


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _row(value: dict[str, str], k: int, where: str) -> _Row:
    x, y, z, qx, qy, qz, qw = parse_floats([value[c] for c in POSE_COLUMNS], where)
    frame = int(parse_floats([value["frame"]], where)[0]) if "frame" in value else k
    time = parse_floats([value["timestamp"]], where)[0] if "timestamp" in value else None
    pose = None
    if all(np.isfinite(v) for v in (x, y, z, qx, qy, qz, qw)):
        pose = pose_from_rt(rotation_from_quaternion(qw, qx, qy, qz, where=where), (x, y, z))
    intr = None
    if all(value.get(c, "") for c in ("fx", "fy", "cx", "cy")):
        intr = tuple(parse_floats([value[c] for c in ("fx", "fy", "cx", "cy")], where))
    return _Row(frame, time, pose, intr)


def _depth_path(folder: Path, frame: int) -> Path | None:
    for ext in (".png", ".npy"):
        path = folder / "depth" / f"{frame:06d}{ext}"
        if path.is_file():
            return path
    return None


def _open(folder: Path, options: ConvertOptions) -> SceneSource:
    video = require_file(folder / "rgb.mp4", "the colour video of a Stray Scanner recording")
    rows = read_odometry(require_file(folder / "odometry.csv", "the camera poses"))
    n_video = count_video_frames(video)
    size = video_meta(video)["size"]
    if all(r.fxfycxcy is not None for r in rows):
        K, _, note = common_intrinsics([make_K(*r.fxfycxcy) for r in rows], [size] * len(rows),
                                       f"{folder / 'odometry.csv'} (fx, fy, cx, cy)")
        k_source = "odometry.csv fx, fy, cx, cy (per frame, median)"
    else:
        K, note = read_camera_matrix(require_file(folder / "camera_matrix.csv", "the 3x3 K")), None
        k_source = "camera_matrix.csv (K of the full video frame)"
    no_pose = sum(r.world_T_cam is None for r in rows)
    no_video = sum(r.world_T_cam is not None and r.frame >= n_video for r in rows)
    usable = {r.frame: r for r in rows if r.world_T_cam is not None and r.frame < n_video}
    if not usable:
        raise SceneError(f"{folder}: no odometry row has both a pose and a video frame")
    has_depth = any(_depth_path(folder, f) is not None for f in usable)
    notes = skipped_note(no_pose, "have no pose (nan in odometry.csv)") + skipped_note(no_video, "have no video frame")
    notes += [note] if note else []

    def frames(skip: int) -> Iterator[Frame]:
        thinner = FrameThinner(skip, options.max_fps)
        for i, image in enumerate(open_video(video)):
            row = usable.get(i)
            if row is None or not thinner.keep(i, row.time):
                continue
            depth = _depth(folder, i, size, options.min_confidence) if has_depth else None
            yield Frame(frame_name(i), image, depth, row.world_T_cam)

    info = {
        "intrinsics_source": k_source,
        "axes": "odometry.csv pose as written (the app turns ARKit's camera 180° about x: OpenCV axes)",
        "depth_source": f"depth/NNNNNN (mm), resized nearest to the video frame; {confidence_note(options.min_confidence)}"
        if has_depth else None,
        "frames_without_pose": no_pose,
        "frames_without_image": no_video,
        "notes": notes,
    }
    return SceneSource(name=folder.resolve().name, source=folder, K_33=K, image_size=size, has_depth=has_depth,
                       num_frames=len(usable), frames=frames, info=info)


def _depth(folder: Path, frame: int, size: tuple[int, int], min_confidence: int) -> np.ndarray:
    """Frame ``frame``'s depth aligned to the video frame (empty without a file), confidence-masked."""
    path = _depth_path(folder, frame)
    if path is None:
        return np.zeros((size[1], size[0]), np.uint16)
    depth = depth_file_to_mm(path, 0.001)
    conf_path = folder / "confidence" / f"{frame:06d}.png"
    conf = read_depth_raw(conf_path) if conf_path.is_file() else None
    return aligned_depth(depth, conf, size, min_confidence, str(conf_path if conf is not None else path))


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is one recording folder (holding ``rgb.mp4`` and ``odometry.csv``), written to OUT."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder (expected a Stray Scanner recording folder)")
    if not (src / "odometry.csv").is_file() and not (src / "rgb.mp4").is_file():
        raise SceneError(f"{src}: no rgb.mp4 or odometry.csv (is this a Stray Scanner recording?)")
    return [Candidate(src.resolve().name, src, lambda: _open(src, options))]
