"""3D Scanner App (iOS) "All Data" export: ``frame_NNNNN.json/.jpg``, ``depth_NNNNN.png``, ``conf_NNNNN.png``.

* ``frame_NNNNN.json``: ``cameraPoseARFrame`` — 16 numbers, the row-major 4×4 **camera-to-world** pose of ARKit's
  camera (ARKit world: +y up, gravity aligned; camera axes +x right, +y up, looking down −z), converted with
  :func:`videomvs.convert.capture.arkit_to_opencv`; ``intrinsics`` — 9 numbers, the row-major 3×3 K of the
  full-size ``frame_NNNNN.jpg``; ``time`` — capture time in seconds (system uptime; used by ``--max-fps``).
* ``frame_NNNNN.jpg``: the colour image. Not every frame has one (the app records depth more often than colour):
  frames without one, or without a pose, are skipped and counted.
* ``depth_NNNNN.png``: uint16 millimetres, 256×192, resized (nearest) to the colour image; ``conf_NNNNN.png``:
  ARKit confidence 0/1/2, pixels below ``--min-confidence`` dropped. Frames without a depth map (when others have
  one) get an empty map (0 = no value), counted.
* ``info.json``: the scan's description; its ``title`` (else the folder name) names the scene.

Frames are named after the number in the file name (``frame_00042.json`` → ``000042.png``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.capture import (
    aligned_depth,
    arkit_to_opencv,
    confidence_note,
    keep_frames,
    numbers,
    read_json,
    skipped_note,
)
from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    common_intrinsics,
    frame_name,
    natural_key,
    read_color,
    read_depth_raw,
    read_depth_uint16,
)
from videomvs.errors import SceneError

OPTION_NAMES = ("min_confidence", "max_fps")
FRAME_RE = re.compile(r"^frame_(\d+)\.json$")


@dataclass
class _Record:
    """One ``frame_NNNNN.json``: its number (and its digits), time, OpenCV-axes pose and K (full-size JPEG)."""

    index: int
    digits: str
    time: float | None
    world_T_cam: np.ndarray
    K_33: np.ndarray


def read_frame_json(path: Path) -> _Record | None:
    """Parse one ``frame_NNNNN.json``; None when it holds no valid pose (tracking not ready).

    Returns:
        The frame's record, its pose in OpenCV camera axes (camera-to-world).
    """
    meta = read_json(path, "a 3D Scanner App frame description")
    if not isinstance(meta, dict):
        raise SceneError(f"{path}: expected a JSON object with 'cameraPoseARFrame' and 'intrinsics'")
    if "intrinsics" not in meta:
        raise SceneError(f"{path}: no 'intrinsics' (3×3 row-major K of the full-size JPEG)")
    K = numbers(meta["intrinsics"], 9, str(path), "intrinsics").reshape(3, 3)
    time = meta.get("time")
    time = float(time) if isinstance(time, (int, float)) and not isinstance(time, bool) else None
    if meta.get("cameraPoseARFrame") is None:
        return None
    pose = numbers(meta["cameraPoseARFrame"], 16, str(path), "cameraPoseARFrame", finite=False).reshape(4, 4)
    if not np.all(np.isfinite(pose)):
        return None
    digits = path.stem.split("_", 1)[1]
    return _Record(int(digits), digits, time, arkit_to_opencv(pose), K)


def _scene_name(folder: Path) -> str:
    info = folder / "info.json"
    if info.is_file():
        meta = read_json(info, "the scan's description")
        title = meta.get("title") if isinstance(meta, dict) else None
        if isinstance(title, str) and title.strip() and "/" not in title:
            return title.strip()
    return folder.resolve().name


def _open(folder: Path, options: ConvertOptions) -> SceneSource:
    records, no_pose, no_image = [], 0, 0
    for path in sorted((p for p in folder.iterdir() if FRAME_RE.match(p.name)), key=lambda p: natural_key(p.name)):
        record = read_frame_json(path)
        if record is None:
            no_pose += 1
        elif not path.with_suffix(".jpg").is_file():
            no_image += 1
        else:
            records.append(record)
    if not records:
        raise SceneError(f"{folder}: no frame has both a colour image (frame_NNNNN.jpg) and a valid pose")
    h, w = read_color(folder / f"frame_{records[0].digits}.jpg").shape[:2]
    K, size, note = common_intrinsics([r.K_33 for r in records], [(w, h)] * len(records),
                                      f"{folder} (frame_*.json intrinsics)")
    with_depth = sum((folder / f"depth_{r.digits}.png").is_file() for r in records)
    notes = skipped_note(no_pose, "have no valid cameraPoseARFrame") + skipped_note(no_image, "have no JPEG")
    notes += [note] if note else []
    if 0 < with_depth < len(records):
        notes.append(f"{len(records) - with_depth} frame(s) have no depth map; written with empty depth")
    times = [r.time for r in records] if options.max_fps else None

    def frames(skip: int) -> Iterator[Frame]:
        for k in keep_frames([r.index for r in records], times, skip, options.max_fps):
            r = records[k]
            image = read_color(folder / f"frame_{r.digits}.jpg")
            depth = _depth(folder, r.digits, (image.shape[1], image.shape[0]), options.min_confidence) \
                if with_depth else None
            yield Frame(frame_name(r.index), image, depth, r.world_T_cam)

    info = {
        "intrinsics_source": "frame_*.json 'intrinsics' (row-major 3×3 for the full-size JPEG)",
        "axes": "cameraPoseARFrame (row-major camera-to-world, ARKit camera axes) · diag(1, -1, -1, 1)",
        "depth_source": ("depth_NNNNN.png (mm), resized nearest to the JPEG; " + confidence_note(options.min_confidence))
        if with_depth else None,
        "frames_without_pose": no_pose,
        "frames_without_image": no_image,
        "notes": notes,
    }
    return SceneSource(name=_scene_name(folder), source=folder, K_33=K, image_size=size, has_depth=with_depth > 0,
                       num_frames=len(records), frames=frames, info=info)


def _depth(folder: Path, digits: str, size: tuple[int, int], min_confidence: int) -> np.ndarray:
    """The frame's depth aligned to its JPEG (empty when it has none), confidence-masked."""
    path = folder / f"depth_{digits}.png"
    if not path.is_file():
        return np.zeros((size[1], size[0]), np.uint16)
    depth = read_depth_uint16(path)
    conf_path = folder / f"conf_{digits}.png"
    conf = read_depth_raw(conf_path) if conf_path.is_file() else None
    return aligned_depth(depth, conf, size, min_confidence, str(conf_path if conf is not None else path))


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is the export folder (holding ``frame_NNNNN.json``); one capture, written to OUT."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder (expected a 3D Scanner App 'All Data' export folder)")
    if not any(FRAME_RE.match(p.name) for p in src.iterdir()):
        raise SceneError(f"{src}: no frame_NNNNN.json files (is this a 3D Scanner App 'All Data' export?)")
    return [Candidate(_scene_name(src), src, lambda: _open(src, options))]
