"""ARKitScenes ``lowres_wide`` sequences (Apple's indoor dataset of iPad Pro LiDAR captures).

A sequence folder ``<video_id>/`` holds:

* ``lowres_wide/<video_id>_<timestamp>.png``: colour frames (256×192); the timestamp (seconds, 3 decimals) in the
  name ties each frame to its pose, intrinsics and depth.
* ``lowres_wide_intrinsics/<video_id>_<timestamp>.pincam``: one line ``w h fx fy cx cy`` for that frame (pixel
  centres at integer coordinates, as the dataset's own loader uses them).
* ``lowres_wide.traj``: lines ``timestamp rx ry rz tx ty tz``: an angle-axis rotation (radians; ``cv2.Rodrigues``)
  and a translation in metres that together map **world to camera** (``p_cam = R p_world + t``, OpenCV camera axes);
  so ``world_T_cam = inv([R | t])``. The world frame is the capture's (z up). Each frame takes the line nearest in
  time within ``--max-time-gap``; frames without one are skipped and counted.
* ``lowres_depth/<name>.png``: uint16 millimetres registered to the colour frame; ``confidence/<name>.png``: ARKit
  confidence 0/1/2, pixels below ``--min-confidence`` dropped.

SRC is a sequence folder or a folder of them (e.g. ``raw/Validation``); scenes are named ``<video_id>``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.capture import aligned_depth, confidence_note, keep_frames, require_file, skipped_note
from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    common_intrinsics,
    frame_name,
    make_K,
    parse_floats,
    read_color,
    read_depth_raw,
    read_depth_uint16,
    read_text_lines,
)
from videomvs.convert.tum import nearest
from videomvs.errors import SceneError

OPTION_NAMES = ("min_confidence", "max_fps", "max_time_gap")
NAME_RE = re.compile(r"^(.+)_(\d+(?:\.\d+)?)\.png$")
PINCAM_GAP_S = 0.0015  # the dataset's own loader also looks 1 ms either side for a frame's .pincam


def read_traj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``lowres_wide.traj``: (timestamps (N,), world_T_cam (N, 4, 4) OpenCV axes); SceneError naming the line."""
    import cv2

    stamps, poses = [], []
    for i, line in enumerate(read_text_lines(path), 1):
        if not line.strip():
            continue
        t, rx, ry, rz, tx, ty, tz = parse_floats(line.split(), f"{path}:{i}", 7)
        cam_T_world = np.eye(4)
        cam_T_world[:3, :3] = cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]
        cam_T_world[:3, 3] = (tx, ty, tz)
        stamps.append(t)
        poses.append(np.linalg.inv(cam_T_world))
    if not poses:
        raise SceneError(f"{path}: holds no poses")
    order = np.argsort(stamps, kind="stable")
    return np.array(stamps)[order], np.stack(poses)[order]


def read_pincam(path: Path) -> tuple[np.ndarray, tuple[int, int]]:
    """One ``.pincam`` file ``w h fx fy cx cy``: (K_33, (w, h)); SceneError naming the file."""
    lines = [line for line in read_text_lines(path) if line.strip()]
    if not lines:
        raise SceneError(f"{path}: empty (expected 'w h fx fy cx cy')")
    w, h, fx, fy, cx, cy = parse_floats(lines[0].split(), f"{path}:1", 6)
    return make_K(fx, fy, cx, cy), (int(round(w)), int(round(h)))


def _frames_of(seq: Path) -> list[tuple[float, Path]]:
    images = []
    for p in (seq / "lowres_wide").iterdir():
        m = NAME_RE.match(p.name)
        if m:
            images.append((float(m.group(2)), p))
    if not images:
        raise SceneError(f"{seq / 'lowres_wide'}: no <video_id>_<timestamp>.png frames")
    return sorted(images)


def _intrinsics_for(seq: Path, frames: list[tuple[float, Path]]) -> tuple[list[np.ndarray | None], list]:
    """Per frame: its K (None without a .pincam within 1.5 ms) and image size from the pincam files."""
    files = []
    for p in (seq / "lowres_wide_intrinsics").glob("*.pincam"):
        m = re.match(r"^(.+)_(\d+(?:\.\d+)?)\.pincam$", p.name)
        if m:
            files.append((float(m.group(2)), p))
    if not files:
        raise SceneError(f"{seq / 'lowres_wide_intrinsics'}: no .pincam files")
    files.sort()
    stamps = np.array([t for t, _ in files])
    Ks, sizes = [], []
    for t, _ in frames:
        j, gap = nearest(stamps, t)
        if gap > PINCAM_GAP_S:
            Ks.append(None)
            sizes.append(None)
            continue
        K, size = read_pincam(files[j][1])
        Ks.append(K)
        sizes.append(size)
    return Ks, sizes


def _open(seq: Path, options: ConvertOptions) -> SceneSource:
    traj_stamps, traj_poses = read_traj(require_file(seq / "lowres_wide.traj", "the camera trajectory"))
    frames_all = _frames_of(seq)
    Ks, sizes = _intrinsics_for(seq, frames_all)
    usable, no_pose, no_k = [], 0, 0
    for (t, path), K, size in zip(frames_all, Ks, sizes):
        j, gap = nearest(traj_stamps, t)
        if gap > options.max_time_gap:
            no_pose += 1
        elif K is None:
            no_k += 1
        else:
            usable.append((t, path, traj_poses[j], K, size))
    if not usable:
        raise SceneError(f"{seq}: no frame has a pose within --max-time-gap {options.max_time_gap} s and a .pincam")
    K, size, note = common_intrinsics([u[3] for u in usable], [u[4] for u in usable], str(seq / "lowres_wide_intrinsics"))
    has_depth = (seq / "lowres_depth").is_dir()
    notes = skipped_note(no_pose, f"have no pose within {options.max_time_gap} s") + skipped_note(
        no_k, "have no .pincam intrinsics") + ([note] if note else [])

    def frames(skip: int) -> Iterator[Frame]:
        for k in keep_frames(list(range(len(usable))), [u[0] for u in usable], skip, options.max_fps):
            t, path, pose, _, _ = usable[k]
            image = read_color(path)
            depth = _depth(seq, path.name, (image.shape[1], image.shape[0]), options.min_confidence) \
                if has_depth else None
            yield Frame(frame_name(k), image, depth, pose)

    info = {
        "intrinsics_source": "lowres_wide_intrinsics/*.pincam (w h fx fy cx cy)",
        "axes": "lowres_wide.traj angle-axis + translation = world -> camera (OpenCV axes), inverted",
        "depth_source": "lowres_depth (mm); " + confidence_note(options.min_confidence) if has_depth else None,
        "frames_without_pose": no_pose,
        "source_files": [[frame_name(k), u[1].name] for k, u in enumerate(usable)],
        "notes": notes,
    }
    return SceneSource(name=seq.name, source=seq, K_33=K, image_size=size, has_depth=has_depth,
                       num_frames=len(usable), frames=frames, info=info)


def _depth(seq: Path, name: str, size: tuple[int, int], min_confidence: int) -> np.ndarray:
    """The frame's registered depth (mm), confidence-masked; empty when the frame has no depth file."""
    path = seq / "lowres_depth" / name
    if not path.is_file():
        return np.zeros((size[1], size[0]), np.uint16)
    conf_path = seq / "confidence" / name
    conf = read_depth_raw(conf_path) if conf_path.is_file() else None
    return aligned_depth(read_depth_uint16(path), conf, size, min_confidence,
                         str(conf_path if conf is not None else path))


def _is_sequence(p: Path) -> bool:
    return p.is_dir() and (p / "lowres_wide").is_dir()


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is a sequence folder (holding ``lowres_wide/``) or a folder of them; each is written to OUT/<video_id>."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder (expected an ARKitScenes sequence folder with lowres_wide/)")
    seqs = [src] if _is_sequence(src) else sorted(p for p in src.iterdir() if _is_sequence(p))
    if not seqs:
        raise SceneError(f"{src}: no ARKitScenes sequence (a folder with lowres_wide/, lowres_wide.traj, "
                         "lowres_wide_intrinsics/)")
    return [Candidate(s.name, s, (lambda s=s: _open(s, options))) for s in seqs]
