"""Microsoft 7-Scenes: ``<scene>/seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}``.

* colour: 640×480 RGB PNG; pose: 4×4 camera-to-world text file per frame.
* depth: uint16 millimetres, 65535 = invalid (written as 0). The raw Kinect depth is **not registered** to the
  colour camera (its focal length is 585 px, the colour camera's 525 px); the paper evaluated on depth rendered
  from the dataset's 3-D models into the colour camera, which ``--rendered-depth DIR`` reads instead.
* intrinsics: fx = fy = 525, cx = 320, cy = 240, those of the colour camera at 640×480, which the official
  DeepVideoMVS exporter writes (``--intrinsics fx fy cx cy`` replaces them, e.g. ``585 585 320 240``).

Output scenes are named ``<scene>-seq-XX`` (``chess-seq-01``), as the official exporter names them.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Iterator

from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    fixed_intrinsics,
    frame_name,
    load_matrix_file,
    read_color,
    read_depth_uint16,
)
from videomvs.errors import SceneError

OPTION_NAMES = ("rendered_depth", "intrinsics")
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
OFFICIAL_K = (525.0, 525.0, 320.0, 240.0)
IMAGE_SIZE = (640, 480)
INVALID_DEPTH = 65535
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.png$")
_SEQ_RE = re.compile(r"seq[-_]?(\d+)", re.IGNORECASE)
_FRAME_NUM_RE = re.compile(r"frame[-_]?(\d+)", re.IGNORECASE)


def _color_frames(seq_dir: Path) -> list[tuple[int, Path]]:
    frames = []
    for p in seq_dir.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            frames.append((int(m.group(1)), p))
    return sorted(frames)


def index_rendered_depth(root: Path) -> dict[tuple[str | None, int, int], Path]:
    """Index the PNG files under ``root`` by (scene or None, sequence number, frame number).

    Accepts the layout of the rendered depth archive the official exporter reads
    (``7scenes_<scene>/train/depth/seq01...frame-000000...png``) and a mirror of the dataset layout
    (``<scene>/seq-01/frame-000000.depth.png``): the sequence and frame numbers are parsed from the path, the scene
    from a path component equal to, or ending in ``_``/``-`` plus, a scene name. Paths naming no scene match any
    scene (a folder holding one scene's maps).
    """
    index: dict[tuple[str | None, int, int], Path] = {}
    for p in sorted(Path(root).rglob("*.png")):
        rel = p.relative_to(root).as_posix()
        seq = _SEQ_RE.search(rel)
        frame = _FRAME_NUM_RE.search(p.name)
        if not seq or not frame:
            continue
        scene = None
        for part in p.relative_to(root).parts:
            if canonical_scene(part) in SCENES:
                scene = canonical_scene(part)
        index[(scene, int(seq.group(1)), int(frame.group(1)))] = p
    return index


def canonical_scene(name: str) -> str:
    """The 7-Scenes scene a folder name refers to (``7scenes_chess`` -> ``chess``), else the name lower-cased."""
    low = name.lower()
    for s in SCENES:
        if low == s or low.endswith("_" + s) or low.endswith("-" + s):
            return s
    return low


def _iter_frames(scene: str, seq_dir: Path, frames: list[tuple[int, Path]], K_size: tuple[int, int],
                 rendered: dict | None, seq_num: int, frame_skip: int) -> Iterator[Frame]:
    for number, color_path in frames:
        if number % frame_skip:
            continue
        stem = f"frame-{number:06d}"
        pose = load_matrix_file(seq_dir / f"{stem}.pose.txt", (4, 4))
        if rendered is not None:
            key = canonical_scene(scene)
            depth_path = rendered.get((key, seq_num, number)) or rendered.get((None, seq_num, number))
            if depth_path is None:
                raise SceneError(f"--rendered-depth: no rendered depth map for {scene} seq-{seq_num:02d} "
                                 f"frame {number} (expected a PNG whose path holds 'seq{seq_num:02d}' or "
                                 f"'seq-{seq_num:02d}' and 'frame-{number:06d}')")
        else:
            depth_path = seq_dir / f"{stem}.depth.png"
        depth = read_depth_uint16(depth_path).copy()
        depth[depth == INVALID_DEPTH] = 0
        image = read_color(color_path)
        if image.shape[:2] != (K_size[1], K_size[0]) or depth.shape != image.shape[:2]:
            raise SceneError(f"{color_path}: image {image.shape[1]}x{image.shape[0]} / depth "
                             f"{depth.shape[1]}x{depth.shape[0]}; expected {K_size[0]}x{K_size[1]} (the size "
                             "the intrinsics are for; see --intrinsics)")
        yield Frame(frame_name(number), image, depth, pose)


def _open(scene: str, seq_dir: Path, options: ConvertOptions, rendered: dict | None) -> SceneSource:
    frames = _color_frames(seq_dir)
    if not frames:
        raise SceneError(f"{seq_dir}: no frame-XXXXXX.color.png files")
    missing = [f"frame-{n:06d}.pose.txt" for n, _ in frames if not (seq_dir / f"frame-{n:06d}.pose.txt").is_file()]
    if missing:
        raise SceneError(f"{seq_dir}: missing pose files {missing[:3]}{' ...' if len(missing) > 3 else ''}")
    seq_num = int(_SEQ_RE.search(seq_dir.name).group(1))
    K, size, k_source = fixed_intrinsics(
        options, OFFICIAL_K, IMAGE_SIZE, frames[0][1],
        "7-Scenes colour camera, fx = fy = 525, cx = 320, cy = 240 (as the official DeepVideoMVS exporter)")
    notes = []
    if rendered is None:
        notes.append("raw Kinect depth is not registered to the colour camera; pass --rendered-depth for the "
                     "rendered depth the paper evaluated on")
    info = {
        "intrinsics_source": k_source,
        "depth_source": f"rendered depth from {options.rendered_depth}" if rendered is not None
        else "raw Kinect depth (mm, 65535 -> 0)",
        "notes": notes,
    }
    return SceneSource(
        name=f"{scene}-{seq_dir.name}", source=seq_dir, K_33=K, image_size=size, has_depth=True,
        num_frames=len(frames) if frames[0][0] == 0 and frames[-1][0] == len(frames) - 1 else None,
        frames=lambda skip: _iter_frames(scene, seq_dir, frames, size, rendered, seq_num, skip),
        info=info,
    )


def _is_seq_dir(p: Path) -> bool:
    return p.is_dir() and _SEQ_RE.fullmatch(p.name) is not None and any(p.glob("frame-*.color.png"))


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is the 7-Scenes root (``chess/``, ``fire/``, ...), one scene folder, or one ``seq-XX`` folder."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder")
    if _is_seq_dir(src):
        pairs = [(src.parent.name, src)]
    else:
        seqs = sorted(p for p in src.iterdir() if _is_seq_dir(p))
        if seqs:
            pairs = [(src.name, p) for p in seqs]
        else:
            pairs = [(d.name, p) for d in sorted(src.iterdir()) if d.is_dir()
                     for p in sorted(d.iterdir()) if _is_seq_dir(p)]
    if not pairs:
        raise SceneError(f"{src}: no seq-XX folders with frame-XXXXXX.color.png files (expected the 7-Scenes "
                         "root, a scene folder such as chess/, or a seq-XX folder)")
    rendered = None
    if options.rendered_depth is not None:
        if not Path(options.rendered_depth).is_dir():
            raise SceneError(f"--rendered-depth {options.rendered_depth}: no such folder")
        rendered = index_rendered_depth(Path(options.rendered_depth))
        if not rendered:
            raise SceneError(f"--rendered-depth {options.rendered_depth}: no PNG files whose path names a "
                             "sequence (seqXX) and a frame (frame-XXXXXX)")
    return [Candidate(f"{scene}-{seq.name}", seq, (lambda scene=scene, seq=seq: _open(scene, seq, options, rendered)))
            for scene, seq in pairs]
