"""Shared machinery of the dataset converters: options, the streaming scene writer, resizing, resumability.

Every converter (one module per format) turns its input into a list of :class:`Candidate` scenes. A candidate
is cheap (a name and a path); :meth:`Candidate.open` reads the headers and returns a :class:`SceneSource`
whose ``frames(frame_skip)`` generator yields one :class:`Frame` at a time, so that a sequence is never held in
memory. :func:`convert_candidates` writes each scene into a hidden temporary folder beside its final place,
validates it with :func:`videomvs.data.scene.load_scene` and only then renames it; a scene folder under its final
name is therefore always complete, and a second run skips it (resumability).

Output layout (see ``docs/conventions.md`` and ``docs/datasets.md``): ``images/NNNNNN.png`` (RGB),
``depth/NNNNNN.png`` (uint16 millimetres, 0 = no value, same names), ``poses.txt`` (one row-major 4×4
camera-to-world per line, NaN rows for invalid poses), ``K.txt`` (3×3 for the written size) and
``conversion.json`` (what was read, which intrinsics, the settings; it doubles as the completion marker).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Iterator, Literal, Sequence

import numpy as np
import tyro
import tyro.constructors

from videomvs.config_utils import parse_size
from videomvs.data.scene import read_image_rgb as read_color  # the one colour-image reader (H×W×3 uint8 RGB)
from videomvs.errors import ConfigError, SceneError
from videomvs.formats.scene import DEPTH_DIR, IMAGES_DIR, metres_to_mm, number_g17, write_poses_and_K
from videomvs.io_utils import write_json_atomic, write_png_atomic
from videomvs.log import logger

def _size_from_args(args: list[str]) -> tuple[int, int]:
    return parse_size(args[0], "--size")


#: ``(width, height)`` that the command line reads as ``WIDTHxHEIGHT`` (one :func:`parse_size` rule).
SizeOption = Annotated[tuple[int, int], tyro.constructors.PrimitiveConstructorSpec(
    nargs=1, metavar="WIDTHxHEIGHT", instance_from_str=_size_from_args,
    is_instance=lambda v: isinstance(v, tuple) and len(v) == 2, str_from_instance=lambda v: [f"{v[0]}x{v[1]}"])]

MARKER_NAME = "conversion.json"
PARTIAL_PREFIX = "."
PARTIAL_SUFFIX = ".partial"


# ----------------------------------------------------------------------------------------------------------------
# options
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class ConvertOptions:
    """Everything a converter may need; each format reads only the fields it declares in ``OPTION_NAMES``.

    The same dataclass is the options of ``videomvs convert`` (nested in its config without a prefix), so the
    command line and the library take one set of fields, types and defaults.
    """

    frame_skip: int = 1
    """Keep every K-th source frame (indices 0, K, 2K, ...; frame names keep the source index)."""
    size: SizeOption | None = None
    """Output size WIDTHxHEIGHT (e.g. 640x480); colour INTER_AREA/LINEAR, depth NEAREST, K scaled. Default: keep."""
    split_file: Path | None = None
    """Convert only the scenes listed in this file (one name per line), e.g. ScanNet's scannetv2_val.txt."""
    overwrite: bool = False
    """Convert again scenes that are already complete (otherwise they are skipped)."""
    rendered_depth: Path | None = None
    """7scenes: folder of rendered depth maps (registered to colour) used instead of the raw Kinect depth."""
    max_time_gap: float = 0.02
    """tum, video, arkitscenes: largest timestamp gap in seconds when pairing frames with poses (and, for tum,
    depth with colour)."""
    tum_intrinsics: Literal["camera", "official"] = "camera"
    """tum: 'camera' = freiburg1/2/3 calibration from the sequence name; 'official' = 525/525/320/240."""
    intrinsics: tuple[float, float, float, float] | None = None
    """7scenes/tum/iclnuim/rgbdscenes: fx fy cx cy at the source resolution, replacing the dataset's values."""
    depth_dir: Path | None = None
    """colmap/nerfstudio: folder of depth maps named like the images (.png or .npy; stem match)."""
    depth_unit: float = 0.001
    """colmap/nerfstudio: metres per depth unit (0.001 = millimetre PNGs)."""
    scale: float = 1.0
    """colmap/nerfstudio: metric scale factor multiplying the pose translations (SfM is scale-free)."""
    undistort: bool = False
    """colmap/nerfstudio: remove lens distortion with OpenCV (default: ignore it with a warning)."""
    images_dir: Path | None = None
    """colmap: folder of the images named in images.txt (default: images/ beside sparse/)."""
    half_pixel: bool = True
    """colmap/nerfstudio: subtract 0.5 px from cx, cy (their pixel centres are at +0.5; ours at integers)."""
    min_confidence: int = 1
    """3dscannerapp/strayscanner/record3d/arkitscenes: drop LiDAR depth pixels whose ARKit confidence is below this
    (0 low, 1 medium, 2 high; 0 keeps every pixel)."""
    max_fps: float | None = None
    """Capture formats with timestamps (video, strayscanner, record3d, arkitscenes, 3dscannerapp): keep at most this
    many frames per second of capture time, after --frame-skip (e.g. 10 for a 60 fps capture)."""
    poses: Path | None = None
    """video: camera poses, camera-to-world: a TUM-style trajectory (timestamp tx ty tz qx qy qz qw, matched to the
    frame times) or one row-major 4x4 (16 numbers) per line, one line per video frame."""
    intrinsics_file: Path | None = None
    """video: a K.txt (3x3, 9 numbers) for the video's frame size (or give --intrinsics FX FY CX CY)."""
    pose_axes: Literal["opencv", "opengl"] = "opencv"
    """video: camera axes of --poses: opencv (x right, y down, looking along +z) or opengl (ARKit, ARCore,
    nerfstudio: x right, y up, looking along -z)."""
    time_offset: float | None = None
    """video: trajectory time of the first video frame (default: the first timestamp of a TUM-style --poses)."""

    def __post_init__(self) -> None:
        if self.frame_skip < 1:
            raise ConfigError(f"--frame-skip must be >= 1, got {self.frame_skip}")
        if self.size is not None and (self.size[0] < 1 or self.size[1] < 1):
            raise ConfigError(f"--size must be positive, got {self.size[0]}x{self.size[1]}")
        if not self.max_time_gap > 0:
            raise ConfigError(f"--max-time-gap must be > 0 seconds, got {self.max_time_gap}")
        if self.tum_intrinsics not in ("camera", "official"):
            raise ConfigError(f"--tum-intrinsics must be 'camera' or 'official', got {self.tum_intrinsics!r}")
        if not (self.depth_unit > 0 and math.isfinite(self.depth_unit)):
            raise ConfigError(f"--depth-unit must be a positive number of metres, got {self.depth_unit}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ConfigError(f"--scale must be a positive finite factor, got {self.scale}")
        if self.min_confidence not in (0, 1, 2):
            raise ConfigError(f"--min-confidence must be 0, 1 or 2 (low, medium, high), got {self.min_confidence}")
        if self.max_fps is not None and not (self.max_fps > 0 and math.isfinite(self.max_fps)):
            raise ConfigError(f"--max-fps must be a positive number of frames per second, got {self.max_fps}")
        if self.pose_axes not in ("opencv", "opengl"):
            raise ConfigError(f"--pose-axes must be 'opencv' or 'opengl', got {self.pose_axes!r}")
        if self.intrinsics is not None:
            fx, fy, cx, cy = self.intrinsics
            if not all(math.isfinite(v) for v in self.intrinsics) or fx <= 0 or fy <= 0:
                raise ConfigError(f"--intrinsics needs finite fx fy cx cy with fx, fy > 0, got {self.intrinsics}")

    def settings(self, names: Sequence[str]) -> dict[str, Any]:
        """The JSON-able values of the named options plus frame_skip and size (compared when resuming)."""
        out: dict[str, Any] = {"frame_skip": self.frame_skip, "size": list(self.size) if self.size else None}
        for name in names:
            value = getattr(self, name)
            if isinstance(value, Path):
                value = str(value.resolve())
            elif isinstance(value, tuple):
                value = list(value)
            out[name] = value
        return out


def read_split_file(path: Path) -> list[str]:
    """Scene names listed in a split file (one per line; blank lines and ``#`` comments ignored)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read split file {path}: {exc.strerror or exc}") from None
    names = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    names = [n for n in names if n]
    if not names:
        raise ConfigError(f"split file {path} lists no scene names")
    return names


# ----------------------------------------------------------------------------------------------------------------
# frames and scenes
# ----------------------------------------------------------------------------------------------------------------


@dataclass
class Frame:
    """One converted frame, at the source's frame size.

    Attributes:
        name: output file stem (``"000010"`` for source frame 10).
        image_rgb: H×W×3 uint8 RGB.
        depth_mm: H×W uint16 millimetres (0 = no value) or None when the scene has no depth.
        world_T_cam: 4×4 float64 camera-to-world pose, all NaN when the pose is invalid.
    """

    name: str
    image_rgb: np.ndarray
    depth_mm: np.ndarray | None
    world_T_cam: np.ndarray


@dataclass
class SceneSource:
    """An opened input scene.

    Attributes:
        name: scene name (output folder name for dataset formats).
        source: the input path (for messages and ``conversion.json``).
        K_33: intrinsics of the frames that ``frames`` yields, at ``image_size``.
        image_size: ``(width, height)`` of the yielded frames.
        has_depth: whether frames carry depth.
        num_frames: number of source frames before skipping (progress bar), or None when unknown.
        frames: ``frames(frame_skip)`` yields the kept frames one by one.
        info: extra facts recorded in ``conversion.json`` (intrinsics source, depth source, notes, ...).
    """

    name: str
    source: Path
    K_33: np.ndarray
    image_size: tuple[int, int]
    has_depth: bool
    num_frames: int | None
    frames: Callable[[int], Iterator[Frame]]
    info: dict[str, Any] = field(default_factory=dict)


@dataclass
class Candidate:
    """A scene found in the input, not yet read: ``open()`` returns its :class:`SceneSource`."""

    name: str
    source: Path
    open: Callable[[], SceneSource]


def frame_name(index: int) -> str:
    """Output stem of source frame ``index``: six digits, like the official exporters (``000042``)."""
    return str(index).zfill(6)


def kept_count(n: int, frame_skip: int) -> int:
    """Number of frames among ``n`` that frame skipping keeps (indices 0, K, 2K, ...)."""
    return (n + frame_skip - 1) // frame_skip


NAN_POSE = np.full((4, 4), np.nan)


def sanitize_pose(world_T_cam: np.ndarray) -> np.ndarray:
    """Return a float64 4×4 copy; any non-finite entry (ScanNet's -inf, NaN) makes the whole pose NaN."""
    pose = np.asarray(world_T_cam, dtype=np.float64).reshape(4, 4).copy()
    if not np.all(np.isfinite(pose)):
        return NAN_POSE.copy()
    return pose


def rotation_from_quaternion(w: float, x: float, y: float, z: float, *, where: str = "") -> np.ndarray:
    """3×3 rotation matrix of the (normalised) unit quaternion ``w + xi + yj + zk`` (Hamilton convention).

    Args:
        w, x, y, z: quaternion components, scalar part first. Any ordering of the input file is the caller's
            business (TUM stores ``qx qy qz qw``, COLMAP and RGB-D Scenes ``qw qx qy qz``).
        where: file/line for the error message.

    Returns:
        R_33 float64, ``R @ v`` rotates v.
    """
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm < 1e-12:
        raise SceneError(f"{where}: quaternion {tuple(q)} is zero or not finite")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_rt(R_33: np.ndarray, t_3: np.ndarray) -> np.ndarray:
    """4×4 homogeneous transform ``[[R, t], [0, 1]]`` (float64)."""
    pose = np.eye(4)
    pose[:3, :3] = R_33
    pose[:3, 3] = np.asarray(t_3, dtype=np.float64).reshape(3)
    return pose


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3×3 pinhole matrix (float64)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def natural_key(text: str) -> list[Any]:
    """Sort key that orders ``frame_2`` before ``frame_10``."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", text)]


def read_text_lines(path: Path) -> list[str]:
    """Lines of a text file; SceneError naming the file when it is missing or unreadable."""
    try:
        return Path(path).read_text(encoding="utf-8", errors="replace").splitlines()
    except FileNotFoundError:
        raise SceneError(f"{path}: file not found") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc.strerror or exc})") from None


def parse_floats(tokens: Sequence[str], where: str, expected: int | None = None) -> list[float]:
    """Parse ``tokens`` as floats; SceneError naming ``where`` (file:line) on failure or a wrong count."""
    if expected is not None and len(tokens) != expected:
        raise SceneError(f"{where}: expected {expected} numbers, found {len(tokens)}")
    try:
        return [float(t) for t in tokens]
    except ValueError:
        raise SceneError(f"{where}: cannot parse numbers from {' '.join(tokens)!r}") from None


def load_matrix_file(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated numeric matrix of exactly ``shape`` (e.g. a 7-Scenes pose file)."""
    rows = [line.split() for line in read_text_lines(path) if line.strip()]
    values = []
    for i, tokens in enumerate(rows, 1):
        values.append(parse_floats(tokens, f"{path}:{i}", shape[1]))
    if len(values) != shape[0]:
        raise SceneError(f"{path}: expected {shape[0]} rows of {shape[1]} numbers, found {len(values)} rows")
    return np.array(values, dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------------
# image I/O and resizing
# ----------------------------------------------------------------------------------------------------------------


def read_depth_raw(path: Path) -> np.ndarray:
    """Read a single-channel depth image unchanged (uint16 for the datasets here); SceneError if unreadable."""
    import cv2

    try:
        data = np.fromfile(str(path), dtype=np.uint8)
    except FileNotFoundError:
        raise SceneError(f"{path}: depth image not found") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc.strerror or exc})") from None
    depth = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH) if data.size else None
    if depth is None or depth.ndim != 2:
        raise SceneError(f"{path}: not a readable single-channel depth image")
    return depth


def read_depth_uint16(path: Path) -> np.ndarray:
    """Read a depth PNG that must be uint16; SceneError naming the file otherwise."""
    depth = read_depth_raw(path)
    if depth.dtype != np.uint16:
        raise SceneError(f"{path}: depth must be a 16-bit PNG, found {depth.dtype}")
    return depth


def resize_color(image_rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize colour to ``(width, height)``: INTER_AREA when shrinking, INTER_LINEAR when enlarging."""
    import cv2

    h, w = image_rgb.shape[:2]
    if (w, h) == tuple(size):
        return image_rgb
    shrink = size[0] <= w and size[1] <= h
    return cv2.resize(image_rgb, tuple(size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_depth(depth_hw: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize depth to ``(width, height)`` with nearest neighbour (never mixes valid and missing depth)."""
    import cv2

    h, w = depth_hw.shape[:2]
    if (w, h) == tuple(size):
        return depth_hw
    return cv2.resize(depth_hw, tuple(size), interpolation=cv2.INTER_NEAREST)


def scale_K(K_33: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics for a resized image: fx, cx times W'/W; fy, cy times H'/H (no half-pixel shift).

    This is the official DeepVideoMVS rule (pixel centres at integer coordinates, see docs/conventions.md).
    """
    K = np.array(K_33, dtype=np.float64).copy()
    K[0, :] *= dst_size[0] / src_size[0]
    K[1, :] *= dst_size[1] / src_size[1]
    K[2, :] = (0.0, 0.0, 1.0)
    return K


class Undistorter:
    """Undistort images (and depth maps) of one camera with OpenCV, keeping the same K.

    Args:
        K_33: intrinsics (integer pixel centres).
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
        size: ``(width, height)`` of the images.
    """

    def __init__(self, K_33: np.ndarray, dist: Sequence[float], size: tuple[int, int]):
        import cv2

        self.size = tuple(size)
        self.map_x, self.map_y = cv2.initUndistortRectifyMap(
            np.asarray(K_33, np.float64), np.asarray(dist, np.float64), None, np.asarray(K_33, np.float64),
            self.size, cv2.CV_32FC1,
        )

    def image(self, image_rgb: np.ndarray) -> np.ndarray:
        """Bilinear undistortion of an H×W×3 image (outside pixels become black)."""
        import cv2

        return cv2.remap(image_rgb, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, depth_hw: np.ndarray) -> np.ndarray:
        """Nearest-neighbour undistortion of a depth map (outside pixels become 0 = no value)."""
        import cv2

        return cv2.remap(depth_hw, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)


# ----------------------------------------------------------------------------------------------------------------
# writing, validation and resumability
# ----------------------------------------------------------------------------------------------------------------


def partial_dir_for(final_dir: Path) -> Path:
    """The hidden temporary folder beside ``final_dir`` where a scene is written before the rename."""
    return final_dir.parent / f"{PARTIAL_PREFIX}{final_dir.name}{PARTIAL_SUFFIX}"


def scene_state(final_dir: Path, settings: dict[str, Any], overwrite: bool = False) -> str:
    """``"missing"``, ``"complete"`` or (with ``overwrite``) ``"replace"`` for an earlier conversion.

    A folder that was not written by the converter is never replaced, even with ``overwrite``.

    Raises:
        ConfigError: the folder holds something else, or (without ``overwrite``) a conversion made with other
            settings.
    """
    if not final_dir.exists():
        return "missing"
    marker = final_dir / MARKER_NAME
    if not final_dir.is_dir() or not marker.is_file():
        raise ConfigError(
            f"{final_dir} exists but was not written by 'videomvs convert' (no {MARKER_NAME}); "
            "remove it or choose another --out"
        )
    try:
        previous = json.loads(marker.read_text(encoding="utf-8")).get("settings")
    except (OSError, ValueError, AttributeError):
        if overwrite:
            return "replace"
        raise ConfigError(f"{marker} is unreadable; remove {final_dir} or pass --overwrite") from None
    if overwrite:
        return "replace"
    if previous != settings:
        raise ConfigError(
            f"{final_dir} was converted with other settings ({previous}); now {settings}. "
            "Pass --overwrite to convert it again, or choose another --out"
        )
    return "complete"


class SceneWriter:
    """Writes one scene frame by frame into a temporary folder; :meth:`finish` validates and renames it.

    Args:
        final_dir: where the complete scene will appear.
        K_33: intrinsics at ``src_size``.
        src_size: ``(width, height)`` of incoming frames.
        out_size: ``(width, height)`` to resize to, or None.
        has_depth: whether frames carry depth (a ``depth/`` folder is written).
    """

    def __init__(self, final_dir: Path, K_33: np.ndarray, src_size: tuple[int, int],
                 out_size: tuple[int, int] | None, has_depth: bool):
        K_33 = np.asarray(K_33, dtype=np.float64)
        if K_33.shape != (3, 3) or not np.all(np.isfinite(K_33)):
            raise SceneError(f"{final_dir.name}: intrinsics must be a finite 3×3 matrix, got {K_33.tolist()}")
        self.final_dir = Path(final_dir)
        self.tmp_dir = partial_dir_for(self.final_dir)
        self.src_size = tuple(src_size)
        self.out_size = tuple(out_size) if out_size else self.src_size
        self.K_out = scale_K(K_33, self.src_size, self.out_size)
        self.has_depth = has_depth
        self.poses: list[np.ndarray] = []
        self.names: list[str] = []
        if self.tmp_dir.exists():  # left over by an interrupted run: start this scene again
            shutil.rmtree(self.tmp_dir)
        (self.tmp_dir / IMAGES_DIR).mkdir(parents=True)
        if has_depth:
            (self.tmp_dir / DEPTH_DIR).mkdir()

    def add(self, frame: Frame) -> None:
        """Resize (if asked) and write one frame's image and depth; remember its pose."""
        image = frame.image_rgb
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise SceneError(f"{self.final_dir.name}/{frame.name}: colour must be H×W×3 uint8, got "
                             f"{image.dtype} {image.shape}")
        h, w = image.shape[:2]
        if (w, h) != self.src_size:
            raise SceneError(f"{self.final_dir.name}/{frame.name}: image is {w}x{h}, expected "
                             f"{self.src_size[0]}x{self.src_size[1]} (the size the intrinsics are for)")
        if frame.name in self.names:
            raise SceneError(f"{self.final_dir.name}: two frames are named {frame.name}")
        write_png_atomic(self.tmp_dir / IMAGES_DIR / f"{frame.name}.png", resize_color(image, self.out_size))
        if self.has_depth:
            depth = frame.depth_mm
            if depth is None or depth.dtype != np.uint16 or depth.shape != (h, w):
                got = "none" if depth is None else f"{depth.dtype} {depth.shape}"
                raise SceneError(f"{self.final_dir.name}/{frame.name}: depth must be uint16 of shape {(h, w)} "
                                 f"(the image size), got {got}")
            write_png_atomic(self.tmp_dir / DEPTH_DIR / f"{frame.name}.png", resize_depth(depth, self.out_size))
        self.poses.append(sanitize_pose(frame.world_T_cam))
        self.names.append(frame.name)

    def finish(self, info: dict[str, Any]) -> Path:
        """Write poses.txt, K.txt and conversion.json, validate with ``load_scene``, rename into place."""
        if not self.names:
            raise SceneError(f"{self.final_dir.name}: no frames to write (check --frame-skip and the input)")
        write_poses_and_K(self.tmp_dir, self.poses, self.K_out, number_g17)
        n_invalid = int(sum(not np.all(np.isfinite(p)) for p in self.poses))
        record = dict(info)
        record.update(
            frames=len(self.names),
            invalid_poses=n_invalid,
            image_size=list(self.out_size),
            source_image_size=list(self.src_size),
            K=self.K_out.tolist(),
            has_depth=self.has_depth,
        )
        write_json_atomic(self.tmp_dir / MARKER_NAME, record)
        from videomvs.data.scene import load_scene

        try:
            load_scene(self.tmp_dir, require_depth=self.has_depth, check_files=True)
        except SceneError as exc:
            raise SceneError(f"{self.final_dir.name}: the converted scene failed validation: {exc}") from None
        if self.final_dir.exists():  # --overwrite: replace the old scene only now that the new one is complete
            trash = self.final_dir.parent / f"{PARTIAL_PREFIX}{self.final_dir.name}.old"
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(self.final_dir, trash)
            os.replace(self.tmp_dir, self.final_dir)
            shutil.rmtree(trash)
        else:
            os.replace(self.tmp_dir, self.final_dir)
        return self.final_dir

    def abort(self) -> None:
        """Remove the temporary folder (after an error or an interruption)."""
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(self.tmp_dir)


@dataclass
class SceneResult:
    """Outcome of one scene: ``status`` is ``"converted"`` or ``"skipped"``."""

    name: str
    path: Path
    status: str
    frames: int = 0


def convert_scene(source: SceneSource, final_dir: Path, options: ConvertOptions, settings: dict[str, Any],
                  fmt: str) -> SceneResult:
    """Stream every kept frame of ``source`` into ``final_dir`` (through a temporary folder), validated.

    Args:
        source: the opened input scene.
        final_dir: output scene folder.
        options: conversion options (size, frame skip).
        settings: the option values recorded in conversion.json and compared when resuming.
        fmt: format name, for conversion.json.

    Returns:
        A :class:`SceneResult` with status ``"converted"``.
    """
    from videomvs.log import progress as progress_bar

    writer = SceneWriter(final_dir, source.K_33, source.image_size, options.size, source.has_depth)
    total = kept_count(source.num_frames, options.frame_skip) if source.num_frames is not None else None
    try:
        with progress_bar(total=total, desc=source.name, unit="frame", dynamic_ncols=True, leave=False) as bar:
            for frame in source.frames(options.frame_skip):
                writer.add(frame)
                bar.update(1)
        info = {"format": fmt, "scene": source.name, "source": str(source.source.resolve()),
                "settings": settings}
        info.update(source.info)
        path = writer.finish(info)
    except BaseException:
        writer.abort()
        raise
    return SceneResult(source.name, path, "converted", len(writer.names))


def select_candidates(candidates: list[Candidate], split_file: Path | None, src: Path) -> list[Candidate]:
    """Keep the candidates named in ``split_file`` (all when None); warn about listed names not found."""
    if not candidates:
        raise SceneError(f"{src}: no scenes of this format found there")
    names = [c.name for c in candidates]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise SceneError(f"{src}: several input scenes share the name(s) {dup}; convert them separately")
    if split_file is None:
        return candidates
    wanted = read_split_file(split_file)
    by_name = {c.name: c for c in candidates}
    missing = [n for n in wanted if n not in by_name]
    chosen = [by_name[n] for n in dict.fromkeys(wanted) if n in by_name]
    if not chosen:
        raise ConfigError(f"none of the {len(wanted)} scenes listed in {split_file} is in {src} "
                          f"(found e.g. {names[:3]})")
    if missing:
        shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
        logger.warning(f"warning: {len(missing)} scene(s) listed in {split_file} are not in {src}: {shown}")
    return chosen


def convert_candidates(fmt: str, candidates: list[Candidate], out_for: Callable[[Candidate], Path],
                       options: ConvertOptions, option_names: Sequence[str],
                       log: Callable[[str], None] = logger.info) -> list[SceneResult]:
    """Convert each candidate scene (skipping complete ones), stopping at the first error.

    Args:
        fmt: format name.
        candidates: scenes to convert, in order.
        out_for: maps a candidate to its output scene folder.
        options: conversion options.
        option_names: the options this format reads (recorded and compared when resuming).
        log: where progress lines go (default: the ``videomvs`` logger, INFO).

    Returns:
        One :class:`SceneResult` per candidate.
    """
    settings = {"format": fmt, **options.settings(option_names)}
    results = []
    for i, cand in enumerate(candidates, 1):
        final_dir = out_for(cand)
        prefix = f"[{i}/{len(candidates)}] {cand.name}"
        if scene_state(final_dir, settings, options.overwrite) == "complete":
            log(f"{prefix}: already converted in {final_dir}, skipping")
            results.append(SceneResult(cand.name, final_dir, "skipped"))
            continue
        source = cand.open()
        for note in source.info.get("notes", []):
            log(f"{prefix}: note: {note}")
        if "intrinsics_source" in source.info:
            log(f"{prefix}: intrinsics: {source.info['intrinsics_source']}")
        result = convert_scene(source, final_dir, options, settings, fmt)
        log(f"{prefix}: wrote {result.frames} frames to {final_dir}")
        results.append(result)
    return results


# ----------------------------------------------------------------------------------------------------------------
# capture formats: one K for all frames, depth maps from files
# ----------------------------------------------------------------------------------------------------------------

INTRINSICS_REL_TOL = 0.01


def common_intrinsics(Ks: Sequence[np.ndarray], sizes: Sequence[tuple[int, int]], where: str,
                      rel_tol: float = INTRINSICS_REL_TOL) -> tuple[np.ndarray, tuple[int, int], str | None]:
    """One K for a scene whose frames may carry their own (phone apps store per-frame intrinsics).

    Args:
        Ks: per-frame (or per-camera) 3×3 intrinsics.
        sizes: matching ``(width, height)``.
        where: file named in errors.
        rel_tol: largest accepted deviation from the median, relative to the median focal length (fx, fy) and to
            the image width/height (cx, cy).

    Returns:
        (median K, the common size, a note when the intrinsics varied, else None).

    Raises:
        SceneError: different image sizes, or intrinsics that vary more than ``rel_tol``.
    """
    unique_sizes = sorted(set(tuple(s) for s in sizes))
    if len(unique_sizes) != 1:
        raise SceneError(f"{where}: frames have different image sizes {unique_sizes[:4]}; the scene layout holds "
                         "one image size and one K")
    size = unique_sizes[0]
    stack = np.stack([np.asarray(K, np.float64) for K in Ks])
    params = stack[:, [0, 1, 0, 1], [0, 1, 2, 2]]  # fx fy cx cy
    median = np.median(params, axis=0)
    scale = np.array([median[0], median[1], size[0], size[1]])
    dev = float(np.max(np.abs(params - median) / scale))
    if dev > rel_tol:
        raise SceneError(f"{where}: the frames' intrinsics differ by up to {100 * dev:.2g} % (more than "
                         f"{100 * rel_tol:g} %); the scene layout holds one K")
    note = None
    if dev > 0:
        note = f"per-frame intrinsics vary by up to {100 * dev:.2g} %; using their median"
    return make_K(*median), size, note


def depth_file_to_mm(path: Path, depth_unit: float) -> np.ndarray:
    """Read a depth map (uint16/float PNG or a .npy array) and convert ``value × depth_unit`` metres to mm.

    Args:
        path: ``.png`` (16-bit) or ``.npy`` (H×W, any numeric dtype) file.
        depth_unit: metres per stored unit (0.001 for millimetres).

    Returns:
        H×W uint16 millimetres (non-finite, negative and > 65.535 m become 0).
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        try:
            raw = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise SceneError(f"{path}: cannot read the depth array ({exc})") from None
        raw = np.squeeze(raw)
        if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.number):
            raise SceneError(f"{path}: depth array must be H×W numeric, found {raw.dtype} {raw.shape}")
    else:
        raw = read_depth_raw(path)
    return metres_to_mm(raw.astype(np.float64) * depth_unit)


def find_depth_file(depth_dir: Path, image_name: str) -> Path | None:
    """The depth map for ``image_name`` in ``depth_dir``: same stem (or full name) with .png or .npy."""
    rel = Path(image_name)
    for stem in (rel.with_suffix(""), rel):
        for ext in (".png", ".npy"):
            for cand in (depth_dir / f"{stem}{ext}", depth_dir / f"{Path(stem).name}{ext}"):
                if cand.is_file():
                    return cand
    return None


def fit_depth(depth_mm: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a depth map to the image size with nearest neighbour (phone depth is often lower resolution)."""
    return resize_depth(depth_mm, size)


def fixed_intrinsics(options: ConvertOptions, default_k: tuple[float, float, float, float],
                     default_size: tuple[int, int], first_image: Path, default_source: str
                     ) -> tuple[np.ndarray, tuple[int, int], str]:
    """K, frame size and a description for datasets whose intrinsics are fixed constants.

    With ``--intrinsics`` the given values apply at the size of ``first_image`` (e.g. a downscaled copy of the
    dataset); otherwise the dataset's ``default_k`` at ``default_size``.
    """
    if options.intrinsics is None:
        return make_K(*default_k), default_size, default_source
    h, w = read_color(first_image).shape[:2]
    values = " ".join(f"{v:g}" for v in options.intrinsics)
    return make_K(*options.intrinsics), (w, h), f"--intrinsics {values} (for {w}x{h} images)"
