"""RGB-D Scenes Dataset v2 (Lai et al.), as the official DeepVideoMVS exporter reads it.

For scene ``XX`` under the dataset root:

* ``imgs/scene_XX/*color*.png``: colour frames (sorted by name, e.g. ``00000-color.png``),
* ``imgs/scene_XX/*depth*.png``: depth with the same name but ``depth`` for ``color``, uint16 in units of
  1/10000 m (as the official exporter reads it), written as ``round(raw / 10)`` mm; values above 50 m become 0,
* ``pc/XX.pose``: one line per frame, ``qw qx qy qz tx ty tz``: the camera-to-world rotation as a unit quaternion
  (scalar part **first**) and the camera position.

Intrinsics: fx = fy = 570.3, cx = 320, cy = 240 at 640×480 (the official exporter's values). Scenes are named
``scene_XX``.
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
    parse_floats,
    pose_from_rt,
    read_color,
    read_depth_uint16,
    read_text_lines,
    rotation_from_quaternion,
)
from videomvs.errors import SceneError

OPTION_NAMES = ("intrinsics",)
OFFICIAL_K = (570.3, 570.3, 320.0, 240.0)
IMAGE_SIZE = (640, 480)
DEPTH_UNITS_PER_M = 10000.0
MAX_DEPTH_M = 50.0


def read_pose_file(path: Path) -> np.ndarray:
    """Parse a ``.pose`` file (``qw qx qy qz tx ty tz`` per line) into (N, 4, 4) camera-to-world poses."""
    poses = []
    for i, line in enumerate(read_text_lines(path), 1):
        if not line.strip():
            continue
        qw, qx, qy, qz, tx, ty, tz = parse_floats(line.split(), f"{path}:{i}", 7)
        poses.append(pose_from_rt(rotation_from_quaternion(qw, qx, qy, qz, where=f"{path}:{i}"), (tx, ty, tz)))
    if not poses:
        raise SceneError(f"{path}: holds no poses")
    return np.stack(poses)


def depth_to_mm(raw: np.ndarray) -> np.ndarray:
    """1/10000 m units to uint16 mm (rounded); beyond 50 m becomes 0."""
    mm = np.round(raw.astype(np.float64) * (1000.0 / DEPTH_UNITS_PER_M))
    mm[mm > MAX_DEPTH_M * 1000.0] = 0
    return mm.astype(np.uint16)


def _open(root: Path, number: str, options: ConvertOptions) -> SceneSource:
    img_dir = root / "imgs" / f"scene_{number}"
    pose_path = root / "pc" / f"{number}.pose"
    if not img_dir.is_dir():
        raise SceneError(f"{img_dir}: folder not found (RGB-D Scenes v2 keeps frames in imgs/scene_XX/)")
    colors = sorted(img_dir.glob("*color*.png"))
    if not colors:
        raise SceneError(f"{img_dir}: no *color*.png files")
    poses = read_pose_file(pose_path)
    if len(poses) < len(colors):
        raise SceneError(f"{pose_path}: {len(poses)} poses for {len(colors)} colour images in {img_dir}")
    notes = [] if len(poses) == len(colors) else [f"{pose_path.name} has {len(poses) - len(colors)} extra pose(s), ignored"]
    depths = []
    for c in colors:
        d = c.with_name(c.name.replace("color", "depth"))
        if not d.is_file():
            raise SceneError(f"{d}: depth image for {c.name} not found")
        depths.append(d)
    K, size, k_source = fixed_intrinsics(options, OFFICIAL_K, IMAGE_SIZE, colors[0],
                                         "official exporter values fx=fy=570.3 cx=320 cy=240")

    def frames(skip: int) -> Iterator[Frame]:
        for i in range(0, len(colors), skip):
            yield Frame(frame_name(i), read_color(colors[i]), depth_to_mm(read_depth_uint16(depths[i])), poses[i])

    info = {"intrinsics_source": k_source,
            "depth_source": "RGB-D Scenes v2 depth, 1/10000 m units, written as round(raw / 10) mm", "notes": notes}
    return SceneSource(name=f"scene_{number}", source=img_dir, K_33=K, image_size=size, has_depth=True,
                       num_frames=len(colors), frames=frames, info=info)


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is the dataset root (holding ``imgs/`` and ``pc/``); every ``pc/XX.pose`` is one scene."""
    src = Path(src)
    if not (src / "pc").is_dir() or not (src / "imgs").is_dir():
        raise SceneError(f"{src}: expected the RGB-D Scenes v2 root with imgs/scene_XX/ and pc/XX.pose")
    poses = sorted((src / "pc").glob("*.pose"))
    if not poses:
        raise SceneError(f"{src / 'pc'}: no .pose files")
    return [Candidate(f"scene_{p.stem}", p, (lambda n=p.stem: _open(src, n, options))) for p in poses]
