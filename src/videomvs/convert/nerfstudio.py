"""nerfstudio ``transforms.json`` (written by ``ns-process-data``, Polycam, Record3D and other phone apps).

* intrinsics ``fl_x, fl_y, cx, cy, w, h`` at the top level or per frame (per-frame values override; they must
  agree within 1 %, their median is used); ``camera_angle_x`` (original NeRF) is accepted when ``fl_x`` is absent.
  nerfstudio puts pixel centres at +0.5 like COLMAP, so cx, cy are reduced by 0.5 (``--no-half-pixel`` keeps them).
  Distortion ``k1 k2 k3 k4 p1 p2`` (camera_model OPENCV) is ignored with a note or removed with ``--undistort``;
  OPENCV_FISHEYE is refused.
* ``frames[].file_path`` relative to the json's folder; ``frames[].transform_matrix`` the camera-to-world pose in
  OpenGL/Blender camera axes (+x right, +y up, +z backwards), converted to OpenCV axes by flipping the camera's
  y and z axes: ``world_T_cam = transform_matrix · diag(1, −1, −1, 1)``. ``--scale`` multiplies translations.
* optional ``frames[].depth_file_path`` (or ``--depth-dir``): ``.png`` or ``.npy``, ``value × --depth-unit``
  metres (default 0.001, nerfstudio's millimetre convention), resized to the image size with nearest neighbour.

Frames are written in natural order of ``file_path`` as ``000000.png`` ... (``conversion.json`` maps them back).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Iterator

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
    read_color,
)
from videomvs.errors import ConfigError, SceneError

OPTION_NAMES = ("scale", "undistort", "depth_dir", "depth_unit", "half_pixel")
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
DIST_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4")


def opengl_to_opencv(world_T_cam_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world pose with OpenGL camera axes (+y up, +z back) -> OpenCV axes (+y down, +z forward)."""
    return np.asarray(world_T_cam_gl, np.float64) @ GL_TO_CV


def _number(obj: dict, key: str, where: str) -> float:
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SceneError(f"{where}: {key!r} must be a finite number, found {value!r}")
    return float(value)


def _resolve_image(base: Path, file_path: str) -> Path:
    path = base / file_path
    if path.suffix == "" and not path.is_file():  # original NeRF data omits the extension
        for ext in (".png", ".jpg", ".jpeg"):
            if path.with_suffix(ext).is_file():
                return path.with_suffix(ext)
    return path


def _intrinsics(meta: dict, frame: dict, where: str, image_size: tuple[int, int] | None) -> tuple:
    """(fx, fy, cx, cy, w, h, dist, model) for one frame, frame keys overriding the global ones."""
    merged = {**meta, **frame}
    model = str(merged.get("camera_model", "OPENCV")).upper()
    if "FISHEYE" in model or "EQUIRECTANGULAR" in model:
        raise SceneError(f"{where}: camera_model {model} is not supported; undistort the images to a pinhole "
                         "camera first")
    if "w" in merged and "h" in merged:
        w, h = int(_number(merged, "w", where)), int(_number(merged, "h", where))
    elif image_size is not None:
        w, h = image_size
    else:
        raise SceneError(f"{where}: no image size ('w', 'h')")
    if "fl_x" in merged:
        fx = _number(merged, "fl_x", where)
        fy = _number(merged, "fl_y", where) if "fl_y" in merged else fx
    elif "camera_angle_x" in merged:
        fx = 0.5 * w / math.tan(0.5 * _number(merged, "camera_angle_x", where))
        fy = 0.5 * h / math.tan(0.5 * _number(merged, "camera_angle_y", where)) if "camera_angle_y" in merged else fx
    else:
        raise SceneError(f"{where}: no focal length ('fl_x' or 'camera_angle_x')")
    cx = _number(merged, "cx", where) if "cx" in merged else w / 2.0
    cy = _number(merged, "cy", where) if "cy" in merged else h / 2.0
    d = {k: _number(merged, k, where) if k in merged else 0.0 for k in DIST_KEYS}
    dist = (d["k1"], d["k2"], d["p1"], d["p2"], d["k3"], d["k4"], 0.0, 0.0) if d["k4"] else \
        (d["k1"], d["k2"], d["p1"], d["p2"], d["k3"])
    return fx, fy, cx, cy, w, h, dist, model


def read_transforms(path: Path) -> dict[str, Any]:
    """Load and shape-check ``transforms.json``; SceneError naming the file."""
    try:
        meta = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except (OSError, ValueError) as exc:
        raise SceneError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list) or not meta["frames"]:
        raise SceneError(f"{path}: expected an object with a non-empty 'frames' list")
    for k, fr in enumerate(meta["frames"]):
        where = f"{path}: frames[{k}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("file_path"), str):
            raise SceneError(f"{where}: needs a 'file_path' string")
        try:
            T = np.array(fr.get("transform_matrix"), dtype=np.float64)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if T.shape not in ((4, 4), (3, 4)):
            raise SceneError(f"{where}: 'transform_matrix' must be a 4×4 (or 3×4) list of numbers")
    return meta


def _open(json_path: Path, options: ConvertOptions) -> SceneSource:
    meta = read_transforms(json_path)
    base = json_path.parent
    frames_meta = sorted(meta["frames"], key=lambda fr: natural_key(fr["file_path"]))
    first_size = None
    if not all(k in {**meta, **frames_meta[0]} for k in ("w", "h")):
        img = _resolve_image(base, frames_meta[0]["file_path"])
        h, w = read_color(img).shape[:2]
        first_size = (w, h)
    offset = 0.5 if options.half_pixel else 0.0
    per_frame = []
    for k, fr in enumerate(frames_meta):
        per_frame.append(_intrinsics(meta, fr, f"{json_path} (frame {fr['file_path']})", first_size))
    Ks = [make_K(fx, fy, cx - offset, cy - offset) for fx, fy, cx, cy, *_ in per_frame]
    K, size, note = common_intrinsics(Ks, [(p[4], p[5]) for p in per_frame], str(json_path))
    notes = [note] if note else []
    dists = sorted(set(p[6] for p in per_frame))
    if len(dists) > 1 and options.undistort:
        raise SceneError(f"{json_path}: frames have different distortion coefficients; cannot undistort")
    dist = dists[0]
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
    n_depth = sum(isinstance(fr.get("depth_file_path"), str) for fr in frames_meta)
    has_depth = depth_dir is not None or n_depth > 0
    if not depth_dir and 0 < n_depth < len(frames_meta):
        raise SceneError(f"{json_path}: only {n_depth} of {len(frames_meta)} frames have a depth_file_path")
    source_files: list[list[str]] = []

    def frames(skip: int) -> Iterator[Frame]:
        for i, fr in enumerate(frames_meta):
            if i % skip:
                continue
            img_path = _resolve_image(base, fr["file_path"])
            image = read_color_checked(img_path, size)
            depth = None
            if has_depth:
                if depth_dir is not None:
                    dpath = find_depth_file(depth_dir, Path(fr["file_path"]).name)
                    if dpath is None:
                        raise SceneError(f"--depth-dir {depth_dir}: no depth map for {fr['file_path']}")
                else:
                    dpath = base / fr["depth_file_path"]
                depth = fit_depth(depth_file_to_mm(dpath, options.depth_unit), size)
            if undistorter is not None:
                image = undistorter.image(image)
                depth = undistorter.depth(depth) if depth is not None else None
            T = np.eye(4)
            T[: len(fr["transform_matrix"])] = np.array(fr["transform_matrix"], dtype=np.float64)
            pose = opengl_to_opencv(T)
            pose[:3, 3] *= options.scale
            source_files.append([frame_name(i), fr["file_path"]])
            yield Frame(frame_name(i), image, depth, pose)

    info = {
        "intrinsics_source": f"{json_path.name} (fl_x, fl_y, cx, cy{', minus 0.5 px' if options.half_pixel else ''})",
        "depth_source": (f"{depth_dir}" if depth_dir is not None else "depth_file_path") + f" × {options.depth_unit} m"
        if has_depth else None,
        "axes": "transform_matrix (OpenGL camera axes) · diag(1, -1, -1, 1)",
        "scale": options.scale,
        "source_files": source_files,
        "notes": notes,
    }
    return SceneSource(name=base.resolve().name, source=json_path, K_33=K, image_size=size, has_depth=has_depth,
                       num_frames=len(frames_meta), frames=frames, info=info)


def read_color_checked(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Read an RGB image and check it has the size the intrinsics are for."""
    image = read_color(path)
    if image.shape[:2] != (size[1], size[0]):
        raise SceneError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, transforms.json says "
                         f"{size[0]}x{size[1]}")
    return image


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is a ``transforms.json`` file or the folder holding it (one capture)."""
    src = Path(src)
    json_path = src / "transforms.json" if src.is_dir() else src
    if not json_path.is_file():
        raise SceneError(f"{src}: no transforms.json")
    return [Candidate(json_path.parent.resolve().name, json_path, lambda: _open(json_path, options))]
