"""Augmented ICL-NUIM (Choi et al. 2015), as the official DeepVideoMVS exporter reads it.

For a sequence ``<seq>`` (``livingroom1``, ``livingroom2``, ``office1``, ``office2``) three siblings are read:

* ``<seq>-color/*.jpg``: colour frames (sorted by name),
* ``<seq>-depth-clean/*.png``: noise-free uint16 depth in millimetres (sorted by name; written unchanged),
* ``<seq>-traj.txt``: the trajectory in the ``.log`` format: per frame a line of three integers (frame ids) and
  four lines of a 4×4 camera-to-world matrix (lines with fewer than four numbers are the id lines).

Frame i of the trajectory goes with the i-th colour and depth file, as in the official exporter. Intrinsics:
fx = fy = 525, cx = 320, cy = 240 at 640×480 (the official exporter's values; ``--intrinsics`` replaces them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    fixed_intrinsics,
    frame_name,
    natural_key,
    parse_floats,
    read_color,
    read_depth_uint16,
    read_text_lines,
)
from videomvs.errors import SceneError

OPTION_NAMES = ("intrinsics",)
OFFICIAL_K = (525.0, 525.0, 320.0, 240.0)
IMAGE_SIZE = (640, 480)
TRAJ_SUFFIX = "-traj.txt"


def read_log_trajectory(path: Path) -> np.ndarray:
    """Parse a ``.log`` trajectory: (N, 4, 4) camera-to-world matrices; SceneError naming the line."""
    rows: list[list[float]] = []
    row_lines: list[int] = []
    for i, line in enumerate(read_text_lines(path), 1):
        tokens = line.split()
        if len(tokens) < 4:  # blank or frame-id line
            if tokens:
                parse_floats(tokens, f"{path}:{i}")
            continue
        rows.append(parse_floats(tokens, f"{path}:{i}", 4))
        row_lines.append(i)
    if not rows or len(rows) % 4:
        raise SceneError(f"{path}: expected blocks of four matrix rows (4 numbers each), found {len(rows)} rows")
    poses = np.array(rows, dtype=np.float64).reshape(-1, 4, 4)
    for k, pose in enumerate(poses):
        if np.all(np.isfinite(pose)) and not np.allclose(pose[3], (0, 0, 0, 1), atol=1e-6):
            raise SceneError(f"{path}:{row_lines[4 * k + 3]}: last matrix row must be 0 0 0 1, found {pose[3].tolist()}")
    return poses


def _open(folder: Path, seq: str, options: ConvertOptions) -> SceneSource:
    color_dir, depth_dir = folder / f"{seq}-color", folder / f"{seq}-depth-clean"
    for d in (color_dir, depth_dir):
        if not d.is_dir():
            raise SceneError(f"{d}: folder not found (augmented ICL-NUIM needs {seq}-color/ and {seq}-depth-clean/)")
    poses = read_log_trajectory(folder / f"{seq}{TRAJ_SUFFIX}")
    colors = sorted(color_dir.glob("*.jpg"), key=lambda p: natural_key(p.name))
    depths = sorted(depth_dir.glob("*.png"), key=lambda p: natural_key(p.name))
    if len(colors) < len(poses) or len(depths) < len(poses):
        raise SceneError(f"{folder / (seq + TRAJ_SUFFIX)}: {len(poses)} poses but {len(colors)} colour (.jpg) and "
                         f"{len(depths)} depth (.png) files")
    notes = []
    if len(colors) > len(poses) or len(depths) > len(poses):
        notes.append(f"only the first {len(poses)} frames have poses; the remaining images are not converted")
    K, size, k_source = fixed_intrinsics(options, OFFICIAL_K, IMAGE_SIZE, colors[0],
                                         "official exporter values fx=fy=525 cx=320 cy=240")

    def frames(skip: int) -> Iterator[Frame]:
        for i in range(0, len(poses), skip):
            yield Frame(frame_name(i), read_color(colors[i]), read_depth_uint16(depths[i]), poses[i])

    info = {"intrinsics_source": k_source, "depth_source": f"{depth_dir.name} (uint16 mm, unchanged)", "notes": notes}
    return SceneSource(name=seq, source=folder / f"{seq}{TRAJ_SUFFIX}", K_33=K, image_size=size,
                       has_depth=True, num_frames=len(poses), frames=frames, info=info)


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is the folder holding ``<seq>-traj.txt`` files (all sequences), or one ``<seq>-traj.txt`` file."""
    src = Path(src)
    if src.is_file() and src.name.endswith(TRAJ_SUFFIX):
        trajs = [src]
    elif src.is_dir():
        trajs = sorted(src.glob(f"*{TRAJ_SUFFIX}"))
    else:
        raise SceneError(f"{src}: no such folder or <seq>-traj.txt file")
    if not trajs:
        raise SceneError(f"{src}: no <seq>-traj.txt files (augmented ICL-NUIM layout: livingroom1-traj.txt, "
                         "livingroom1-color/, livingroom1-depth-clean/)")
    out = []
    for t in trajs:
        seq = t.name[: -len(TRAJ_SUFFIX)]
        out.append(Candidate(seq, t, (lambda folder=t.parent, seq=seq: _open(folder, seq, options))))
    return out
