"""TUM RGB-D: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and the ``rgb/``, ``depth/`` folders of a sequence.

* ``rgb.txt`` / ``depth.txt``: ``timestamp filename`` lines (``#`` comments).
* ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw`` lines: the camera-to-world pose of the colour camera's
  optical centre (quaternion scalar part **last**).
* depth: uint16 PNG with 5000 units per metre, written as millimetres (``round(raw / 5)``).

Association, as the official exporter: every depth frame is paired with the nearest colour frame and the nearest
ground-truth pose in time; unlike the official exporter a maximum gap applies (``--max-time-gap``, 0.02 s): a depth
frame without a colour frame that close is dropped, and one without a pose that close is kept with a NaN pose.
Frames are named after the depth frame's index in ``depth.txt``.

Intrinsics: with ``--tum-intrinsics camera`` (default) the calibration of the sensor named in the sequence
(``freiburg1``/``freiburg2``/``freiburg3``), falling back to the official exporter's 525/525/320/240 when the name
gives no camera; ``--tum-intrinsics official`` always uses the latter. Distortion (freiburg1/2) is ignored.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.common import (
    NAN_POSE,
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    frame_name,
    make_K,
    parse_floats,
    pose_from_rt,
    read_color,
    read_depth_uint16,
    read_text_lines,
    rotation_from_quaternion,
)
from videomvs.errors import SceneError

OPTION_NAMES = ("max_time_gap", "tum_intrinsics", "intrinsics")
DEPTH_FACTOR = 5000.0
OFFICIAL_K = (525.0, 525.0, 320.0, 240.0)
# The TUM benchmark's calibrations of the colour cameras (fx, fy, cx, cy at 640x480).
CAMERA_K = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
IMAGE_SIZE = (640, 480)


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Parse ``rgb.txt``/``depth.txt``: (timestamps (N,) float64, file names); SceneError with the line."""
    stamps, names = [], []
    for i, line in enumerate(read_text_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        if len(tokens) < 2:
            raise SceneError(f"{path}:{i}: expected 'timestamp filename', found {line!r}")
        stamps.append(parse_floats(tokens[:1], f"{path}:{i}")[0])
        names.append(tokens[1])
    if not names:
        raise SceneError(f"{path}: lists no frames")
    return np.array(stamps), names


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``groundtruth.txt``: (timestamps (N,), world_T_cam (N,4,4)); SceneError naming the line."""
    stamps, poses = [], []
    for i, line in enumerate(read_text_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        t, tx, ty, tz, qx, qy, qz, qw = parse_floats(line.split(), f"{path}:{i}", 8)
        stamps.append(t)
        poses.append(pose_from_rt(rotation_from_quaternion(qw, qx, qy, qz, where=f"{path}:{i}"), (tx, ty, tz)))
    if not poses:
        raise SceneError(f"{path}: holds no poses")
    return np.array(stamps), np.stack(poses)


def nearest(stamps_sorted: np.ndarray, t: float) -> tuple[int, float]:
    """Index into ``stamps_sorted`` of the timestamp closest to ``t``, and the absolute gap."""
    j = int(np.searchsorted(stamps_sorted, t))
    best = min((k for k in (j - 1, j) if 0 <= k < len(stamps_sorted)), key=lambda k: abs(stamps_sorted[k] - t))
    return best, abs(float(stamps_sorted[best]) - t)


def camera_of(name: str) -> str | None:
    """``freiburg1``/``2``/``3`` when the sequence name says which sensor recorded it, else None."""
    m = re.search(r"freiburg([123])|fr([123])", name.lower())
    return f"freiburg{m.group(1) or m.group(2)}" if m else None


def intrinsics_for(name: str, options: ConvertOptions) -> tuple[np.ndarray, str]:
    """(K_33 at 640×480, a sentence saying where it comes from) for sequence ``name``."""
    if options.intrinsics is not None:
        return make_K(*options.intrinsics), f"--intrinsics {' '.join(f'{v:g}' for v in options.intrinsics)}"
    cam = camera_of(name)
    if options.tum_intrinsics == "camera" and cam is not None:
        fx, fy, cx, cy = CAMERA_K[cam]
        return make_K(*CAMERA_K[cam]), f"TUM {cam} calibration fx={fx} fy={fy} cx={cx} cy={cy} (from the sequence name)"
    why = "--tum-intrinsics official" if options.tum_intrinsics == "official" else "the sequence name names no freiburg camera"
    return make_K(*OFFICIAL_K), f"official exporter default fx=fy=525 cx=320 cy=240 ({why})"


def associate(depth_stamps: np.ndarray, rgb_stamps: np.ndarray, gt_stamps: np.ndarray,
              max_gap: float) -> list[tuple[int, int | None, int | None]]:
    """For each depth frame i: (i, nearest rgb index or None, nearest pose index or None) within ``max_gap``.

    Inputs need not be sorted; the returned indices refer to the inputs' order.
    """
    rgb_order, gt_order = np.argsort(rgb_stamps, kind="stable"), np.argsort(gt_stamps, kind="stable")
    rgb_sorted, gt_sorted = rgb_stamps[rgb_order], gt_stamps[gt_order]
    out = []
    for i, t in enumerate(depth_stamps):
        r, r_gap = nearest(rgb_sorted, float(t))
        g, g_gap = nearest(gt_sorted, float(t))
        out.append((i, int(rgb_order[r]) if r_gap <= max_gap else None,
                    int(gt_order[g]) if g_gap <= max_gap else None))
    return out


def _open(seq: Path, options: ConvertOptions) -> SceneSource:
    depth_stamps, depth_names = read_file_list(seq / "depth.txt")
    rgb_stamps, rgb_names = read_file_list(seq / "rgb.txt")
    gt_stamps, gt_poses = read_groundtruth(seq / "groundtruth.txt")
    pairs = associate(depth_stamps, rgb_stamps, gt_stamps, options.max_time_gap)
    no_rgb = sum(r is None for _, r, _ in pairs)
    no_pose = sum(r is not None and g is None for _, r, g in pairs)
    K, k_source = intrinsics_for(seq.name, options)
    size = IMAGE_SIZE
    if options.intrinsics is not None:  # user intrinsics apply at the images' own size
        first = next((r for _, r, _ in pairs if r is not None), 0)
        h, w = read_color(seq / rgb_names[first]).shape[:2]
        size = (w, h)
    notes = []
    if no_rgb:
        notes.append(f"{no_rgb} depth frame(s) have no colour frame within {options.max_time_gap} s and are dropped")
    if no_pose:
        notes.append(f"{no_pose} frame(s) have no ground-truth pose within {options.max_time_gap} s (NaN pose)")

    def frames(skip: int) -> Iterator[Frame]:
        for i, r, g in pairs:
            if i % skip or r is None:
                continue
            depth_raw = read_depth_uint16(seq / depth_names[i])
            depth_mm = np.round(depth_raw.astype(np.float64) * (1000.0 / DEPTH_FACTOR)).astype(np.uint16)
            image = read_color(seq / rgb_names[r])
            pose = gt_poses[g] if g is not None else NAN_POSE
            yield Frame(frame_name(i), image, depth_mm, pose)

    info = {
        "intrinsics_source": k_source,
        "depth_source": "TUM depth PNG, 5000 units per metre, written as round(raw / 5) mm",
        "association": {"reference": "depth", "max_time_gap_s": options.max_time_gap,
                        "dropped_without_color": no_rgb, "without_pose": no_pose},
        "notes": notes,
    }
    return SceneSource(name=seq.name, source=seq, K_33=K, image_size=size, has_depth=True,
                       num_frames=len(pairs), frames=frames, info=info)


def _is_sequence(p: Path) -> bool:
    return p.is_dir() and (p / "rgb.txt").is_file() and (p / "depth.txt").is_file()


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is one sequence folder (holding ``rgb.txt``) or a folder of sequences; names are the folder names."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder")
    seqs = [src] if _is_sequence(src) else sorted(p for p in src.iterdir() if _is_sequence(p))
    if not seqs:
        raise SceneError(f"{src}: no TUM sequence (a folder with rgb.txt, depth.txt and groundtruth.txt)")
    for s in seqs:
        if not (s / "groundtruth.txt").is_file():
            raise SceneError(f"{s}: groundtruth.txt not found")
    return [Candidate(s.name, s, (lambda s=s: _open(s, options))) for s in seqs]
