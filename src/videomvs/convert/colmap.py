"""COLMAP text models (``cameras.txt``, ``images.txt``) of a video or phone capture.

* ``cameras.txt``: ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...``; models SIMPLE_PINHOLE (f cx cy), PINHOLE
  (fx fy cx cy), SIMPLE_RADIAL (f cx cy k), RADIAL (f cx cy k1 k2), OPENCV (fx fy cx cy k1 k2 p1 p2) and
  FULL_OPENCV (fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6). COLMAP puts the centre of the top-left pixel at (0.5, 0.5);
  the project at (0, 0), so cx, cy are reduced by 0.5 (``--no-half-pixel`` keeps them).
  Distortion is ignored with a printed note, or removed with ``--undistort`` (OpenCV, same K).
* ``images.txt``: two lines per image, ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`` then the 2-D points
  (ignored). ``(q, t)`` is the world-to-camera transform (``x_cam = R(q) x_world + t``, OpenCV axes), so
  ``world_T_cam = [Rᵀ | −Rᵀ t]``. SfM has no metric scale: ``--scale`` multiplies the translations.
* images are read from ``--images-dir`` (default: ``images/`` next to ``sparse/`` or inside SRC); frames are the
  registered images in natural name order, written as ``000000.png`` ... (``conversion.json`` maps them back).
* depth only with ``--depth-dir``: maps named like the images (``.png`` or ``.npy``), ``value × --depth-unit``
  metres (default 0.001: millimetre PNGs), resized to the image size with nearest neighbour.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    Undistorter,
    common_intrinsics,
    depth_file_to_mm,
    find_depth_file,
    fit_depth,
    frame_name,
    make_K,
    natural_key,
    parse_floats,
    pose_from_rt,
    read_color,
    read_text_lines,
    rotation_from_quaternion,
)
from videomvs.errors import ConfigError, SceneError

OPTION_NAMES = ("scale", "undistort", "depth_dir", "depth_unit", "images_dir", "half_pixel")
# model -> (number of params, function params -> (fx, fy, cx, cy, OpenCV distortion coefficients))
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], list(p[4:8]))),
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3], list(p[4:12]))),
}


@dataclass(frozen=True)
class ColmapCamera:
    """A camera of ``cameras.txt`` in COLMAP's own pixel convention (top-left pixel centre at 0.5, 0.5)."""

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...]


def read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    """Parse ``cameras.txt``; SceneError naming the line for unknown models or bad numbers."""
    cams = {}
    for i, line in enumerate(read_text_lines(path), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tokens = line.split()
        where = f"{path}:{i}"
        if len(tokens) < 4:
            raise SceneError(f"{where}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...', found {line!r}")
        model = tokens[1].upper()
        if model not in CAMERA_MODELS:
            raise SceneError(f"{where}: camera model {model} is not supported (supported: "
                             f"{', '.join(CAMERA_MODELS)}); undistort with 'colmap image_undistorter' first")
        n, unpack = CAMERA_MODELS[model]
        try:
            cam_id, width, height = int(tokens[0]), int(tokens[2]), int(tokens[3])
        except ValueError:
            raise SceneError(f"{where}: camera id, width and height must be integers, found {tokens[:4]}") from None
        fx, fy, cx, cy, dist = unpack(parse_floats(tokens[4:], where, n))
        cams[cam_id] = ColmapCamera(model, width, height, fx, fy, cx, cy, tuple(dist))
    if not cams:
        raise SceneError(f"{path}: holds no cameras")
    return cams


@dataclass(frozen=True)
class ColmapImage:
    """A registered image of ``images.txt``: ``cam_T_world`` 4×4 float64 (world-to-camera)."""

    image_id: int
    name: str
    camera_id: int
    cam_T_world: np.ndarray


def read_images_txt(path: Path) -> list[ColmapImage]:
    """Parse ``images.txt`` (an image line, then its points line); SceneError naming the line."""
    lines = read_text_lines(path)
    images = []
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        if line.startswith("#") or not line:
            i += 1
            continue
        tokens = line.split()
        where = f"{path}:{i + 1}"
        if len(tokens) < 10:
            raise SceneError(f"{where}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME', found {line!r}")
        qw, qx, qy, qz, tx, ty, tz = parse_floats(tokens[1:8], where, 7)
        try:
            image_id, camera_id = int(tokens[0]), int(tokens[8])
        except ValueError:
            raise SceneError(f"{where}: IMAGE_ID and CAMERA_ID must be integers") from None
        R = rotation_from_quaternion(qw, qx, qy, qz, where=where)
        images.append(ColmapImage(image_id, " ".join(tokens[9:]), camera_id, pose_from_rt(R, (tx, ty, tz))))
        i += 2  # skip the POINTS2D line (may be empty)
    if not images:
        raise SceneError(f"{path}: holds no registered images")
    return images


def world_T_cam_from_colmap(cam_T_world: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Invert COLMAP's world-to-camera transform and scale the translation to metres."""
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    return pose_from_rt(R.T, -scale * (R.T @ t))


def find_model(src: Path) -> Path:
    """The folder holding ``cameras.txt``/``images.txt``: SRC, SRC/sparse/0 or SRC/sparse."""
    for cand in (src, src / "sparse" / "0", src / "sparse"):
        if (cand / "cameras.txt").is_file() and (cand / "images.txt").is_file():
            return cand
    for cand in (src, src / "sparse" / "0", src / "sparse"):
        if (cand / "cameras.bin").is_file():
            raise SceneError(f"{cand}: only a binary COLMAP model; convert it with 'colmap model_converter "
                             f"--input_path {cand} --output_path {cand} --output_type TXT'")
    raise SceneError(f"{src}: no COLMAP text model (cameras.txt and images.txt in it, in sparse/0/ or in sparse/)")


def find_images_dir(src: Path, model: Path, options: ConvertOptions) -> Path:
    """``--images-dir`` or the first existing ``images/`` folder in SRC or above the model folder."""
    if options.images_dir is not None:
        if not Path(options.images_dir).is_dir():
            raise ConfigError(f"--images-dir {options.images_dir}: no such folder")
        return Path(options.images_dir)
    for cand in (src / "images", model.parent / "images", model.parent.parent / "images"):
        if cand.is_dir():
            return cand
    raise ConfigError(f"{src}: no images/ folder found; pass --images-dir")


def _open(src: Path, options: ConvertOptions) -> SceneSource:
    model = find_model(src)
    cams = read_cameras_txt(model / "cameras.txt")
    images = sorted(read_images_txt(model / "images.txt"), key=lambda im: natural_key(im.name))
    images_dir = find_images_dir(src, model, options)
    for im in images:
        if im.camera_id not in cams:
            raise SceneError(f"{model / 'images.txt'}: image {im.name} uses camera {im.camera_id}, "
                             "which cameras.txt does not define")
    used = [cams[im.camera_id] for im in images]
    offset = 0.5 if options.half_pixel else 0.0
    Ks = [make_K(c.fx, c.fy, c.cx - offset, c.cy - offset) for c in used]
    K, size, note = common_intrinsics(Ks, [(c.width, c.height) for c in used], str(model / "cameras.txt"))
    notes = [note] if note else []
    dists = sorted(set(c.dist for c in used))
    dist = dists[0] if dists else ()
    if len(dists) > 1 and options.undistort:
        raise SceneError(f"{model / 'cameras.txt'}: the images use cameras with different distortion; "
                         "undistort with 'colmap image_undistorter' first")
    undistorter = None
    if any(abs(v) > 0 for v in dist):
        if options.undistort:
            undistorter = Undistorter(K, dist, size)
            notes.append(f"undistorting with OpenCV (coefficients {list(dist)}), K unchanged")
        else:
            notes.append(f"distortion coefficients {list(dist)} are ignored (pass --undistort to remove them)")
    depth_dir = Path(options.depth_dir) if options.depth_dir is not None else None
    if depth_dir is not None and not depth_dir.is_dir():
        raise ConfigError(f"--depth-dir {depth_dir}: no such folder")
    source_files: list[list[str]] = []

    def frames(skip: int) -> Iterator[Frame]:
        for i, im in enumerate(images):
            if i % skip:
                continue
            image = read_color(images_dir / im.name)
            if image.shape[:2] != (size[1], size[0]):
                raise SceneError(f"{images_dir / im.name}: image is {image.shape[1]}x{image.shape[0]}, "
                                 f"cameras.txt says {size[0]}x{size[1]}")
            depth = None
            if depth_dir is not None:
                path = find_depth_file(depth_dir, im.name)
                if path is None:
                    raise SceneError(f"--depth-dir {depth_dir}: no depth map for {im.name} "
                                     f"(expected {Path(im.name).stem}.png or .npy)")
                depth = fit_depth(depth_file_to_mm(path, options.depth_unit), size)
            if undistorter is not None:
                image = undistorter.image(image)
                depth = undistorter.depth(depth) if depth is not None else None
            source_files.append([frame_name(i), im.name])
            yield Frame(frame_name(i), image, depth, world_T_cam_from_colmap(im.cam_T_world, options.scale))

    info = {
        "intrinsics_source": f"{model / 'cameras.txt'} ({', '.join(sorted(set(c.model for c in used)))}"
                             f"{', cx and cy minus 0.5 px' if options.half_pixel else ''})",
        "depth_source": f"{depth_dir} × {options.depth_unit} m" if depth_dir is not None else None,
        "scale": options.scale,
        "source_files": source_files,
        "notes": notes,
    }
    return SceneSource(name=src.resolve().name, source=src, K_33=K, image_size=size,
                       has_depth=depth_dir is not None, num_frames=len(images), frames=frames, info=info)


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is one capture: a COLMAP project (``sparse/0``, ``images/``) or a text model folder."""
    src = Path(src)
    if not src.is_dir():
        raise SceneError(f"{src}: no such folder")
    find_model(src)
    return [Candidate(src.resolve().name, src, lambda: _open(src, options))]
