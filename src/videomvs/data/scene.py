"""Reading and validating a posed RGB(-D) scene folder in the official DeepVideoMVS test layout.

Layout (see ``docs/scenes.md``)::

    SCENE/
      images/*.png|jpg|jpeg   colour images; frame order = sorted file names
      depth/*.png             optional, uint16 millimetres, same stems as the images
      poses.txt               one row-major 4×4 camera-to-world pose (world_T_cam) per line
      K.txt                   3×3 pinhole intrinsics of the (undistorted) images

Everything is validated up front by :func:`load_scene`; every problem raises :class:`videomvs.errors.SceneError`
whose message names the offending file (and line, for ``poses.txt``). Frames, axes and units follow
``docs/conventions.md``.
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from videomvs.errors import SceneError
from videomvs.formats.scene import DEPTH_DIR, DEPTH_SUFFIX, IMAGE_SUFFIXES, IMAGES_DIR, K_FILE, POSES_FILE

ORTHONORMAL_TOL = 1e-3
"""Largest accepted ``max |RᵀR − I|`` of a pose rotation (HoloLens poses are orthonormal to ~1e-5 only)."""

LAST_ROW_TOL = 1e-6
"""Largest accepted deviation of a pose's last row from ``0 0 0 1``."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"
_JPEG_SOS = b"\xff\xda"


@dataclass(frozen=True, eq=False)
class Scene:
    """A validated scene folder.

    Attributes:
        root: the scene folder.
        names: image file names (e.g. ``"00003.png"``), sorted; frame ``i`` is ``names[i]``.
        image_paths: ``root / "images" / names[i]``.
        depth_paths: the matching depth PNGs, or ``None`` when the scene has no ``depth/`` folder.
        world_T_cam: ``(N, 4, 4)`` float64 camera-to-world poses; a pose with any NaN/inf entry means
            tracking was lost for that frame.
        K: ``(3, 3)`` float64 intrinsics for the images' own resolution.
        image_size: ``(width, height)`` of every image, in pixels.
    """

    root: Path
    names: list[str]
    image_paths: list[Path]
    depth_paths: list[Path] | None
    world_T_cam: np.ndarray
    K: np.ndarray
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def has_depth(self) -> bool:
        """Whether the scene has ground-truth depth for every frame."""
        return self.depth_paths is not None

    def pose_valid(self, i: int) -> bool:
        """Whether frame ``i`` has a finite pose (``False`` means tracking was lost)."""
        return bool(np.isfinite(self.world_T_cam[i]).all())

    def index_of(self, name: str) -> int:
        """The frame index of image file ``name``; raises :class:`SceneError` if the scene has no such image."""
        try:
            return self.names.index(name)
        except ValueError:
            raise SceneError(f"{self.root / 'images'}: no image named {name!r}") from None

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as an H×W×3 uint8 RGB image (see :func:`read_image_rgb`)."""
        return read_image_rgb(self.image_paths[i])

    def depth(self, i: int) -> np.ndarray:
        """Ground-truth depth of frame ``i`` as H×W float32 metres (0 = no value); needs a ``depth/`` folder."""
        if self.depth_paths is None:
            raise SceneError(f"{self.root}: the scene has no depth/ folder")
        return read_depth_m(self.depth_paths[i])


# ----------------------------------------------------------------------------------------------------------------
# single files


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: {what} file does not exist") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: expected a {what} file, found a folder") from None
    except OSError as exc:
        raise SceneError(f"{path}: cannot read {what} file ({exc.strerror or exc})") from None


def _check_complete(path: Path, data: bytes) -> None:
    """Raise SceneError if a PNG/JPEG file is empty or visibly truncated (decoders may return partial images)."""
    if len(data) == 0:
        raise SceneError(f"{path}: the file is empty")
    if data.startswith(_PNG_SIGNATURE):
        if _PNG_IEND not in data[-64:] and data.rfind(_PNG_IEND) < 0:  # trailing bytes after IEND are tolerated
            raise SceneError(f"{path}: truncated PNG (no IEND chunk at the end of the file)")
    elif data.startswith(_JPEG_SOI):
        # the end-of-image marker must follow the last start-of-scan (trailers after it, e.g. from phones, are fine)
        if _JPEG_EOI not in data[-64:] and data.rfind(_JPEG_EOI) < data.rfind(_JPEG_SOS):
            raise SceneError(f"{path}: truncated JPEG (no end-of-image marker at the end of the file)")


# libjpeg reports damaged entropy-coded data only as a warning printed on stderr (and OpenCV then returns the
# garbled image); these are the warnings (libjpeg-turbo's jerror.h, JWRN_*) that mean the pixels are wrong.
_LIBJPEG_CORRUPTION = (
    "Corrupt JPEG data",  # extraneous bytes before a marker, bad Huffman/arithmetic code, premature end of segment
    "Premature end of JPEG file",
    "Inconsistent progression sequence",
    "Invalid SOS parameters",
)
_LIBJPEG_HARMLESS = ("bad ICC marker",)  # a damaged colour profile: the image data are intact
_stderr_lock = threading.Lock()


def _new_stderr_lock() -> None:
    global _stderr_lock
    _stderr_lock = threading.Lock()  # a child forked while another thread decoded must not inherit a held lock


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_stderr_lock)


def _imdecode_capturing_stderr(buf: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` with file descriptor 2 redirected to a temporary file: (image, what was printed).

    Serialised by a lock; anything other threads print meanwhile is captured too, so the caller passes what is not
    a libjpeg warning back to stderr. Where descriptor 2 cannot be duplicated, decodes without capturing.
    """
    import cv2

    with _stderr_lock:
        try:
            sys.stderr.flush()
        except (AttributeError, OSError, ValueError):
            pass
        try:
            saved = os.dup(2)
        except OSError:
            return cv2.imdecode(buf, flags), ""
        try:
            with tempfile.TemporaryFile() as capture:
                os.dup2(capture.fileno(), 2)
                try:
                    image = cv2.imdecode(buf, flags)
                finally:
                    os.dup2(saved, 2)
                capture.seek(0)
                text = capture.read().decode("utf-8", errors="replace")
        finally:
            os.close(saved)
    return image, text


def _decode_jpeg(path: Path, buf: np.ndarray, flags: int) -> np.ndarray | None:
    image, printed = _imdecode_capturing_stderr(buf, flags)
    corrupt: list[str] = []
    passed_on: list[str] = []
    for line in printed.splitlines(keepends=True):
        text = line.strip()
        if any(m in text for m in _LIBJPEG_CORRUPTION) and not any(m in text for m in _LIBJPEG_HARMLESS):
            corrupt.append(text)
        else:
            passed_on.append(line)
    if passed_on:
        try:
            sys.stderr.write("".join(passed_on))
            sys.stderr.flush()
        except (AttributeError, OSError, ValueError):
            pass
    if corrupt:
        raise SceneError(f"{path}: corrupt JPEG, the image would be garbled (libjpeg: {corrupt[0]})")
    return image


def _decode(path: Path, data: bytes, flags: int) -> np.ndarray:
    import cv2

    _check_complete(path, data)
    buf = np.frombuffer(data, dtype=np.uint8)
    image = _decode_jpeg(path, buf, flags) if data.startswith(_JPEG_SOI) else cv2.imdecode(buf, flags)
    if image is None or image.size == 0:
        raise SceneError(f"{path}: not a readable image (corrupt or unsupported format)")
    return image


def read_image_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read a colour image as RGB.

    Args:
        path: a PNG or JPEG file (grey images are expanded to three channels, as ``cv2.IMREAD_COLOR`` does).

    Returns:
        ``(H, W, 3)`` uint8 RGB array.

    Raises:
        SceneError: naming the file, if it is missing, empty, truncated, not decodable, or a JPEG whose data
            libjpeg reports as corrupt (it would decode to a garbled image).
    """
    import cv2

    path = Path(path)
    bgr = _decode(path, _read_bytes(path, "image"), cv2.IMREAD_COLOR)
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise SceneError(f"{path}: expected an 8-bit colour image, got shape {bgr.shape} dtype {bgr.dtype}")
    return np.ascontiguousarray(bgr[..., ::-1])


def read_depth_u16(path: str | os.PathLike) -> np.ndarray:
    """Read a depth PNG without conversion.

    Returns:
        ``(H, W)`` uint16 millimetres.

    Raises:
        SceneError: naming the file, if it is missing, truncated, not decodable, or not single-channel uint16.
    """
    import cv2

    path = Path(path)
    depth = _decode(path, _read_bytes(path, "depth"), cv2.IMREAD_UNCHANGED)
    if depth.dtype != np.uint16:
        raise SceneError(f"{path}: depth must be a uint16 PNG in millimetres, found dtype {depth.dtype}")
    if depth.ndim != 2:
        raise SceneError(f"{path}: depth must have a single channel, found shape {depth.shape}")
    return depth


def read_depth_m(path: str | os.PathLike) -> np.ndarray:
    """Read a depth PNG (uint16 millimetres) as metres.

    Returns:
        ``(H, W)`` float32 depth in metres (camera z); 0 means no measurement.

    Raises:
        SceneError: as :func:`read_depth_u16`.
    """
    return read_depth_u16(path).astype(np.float32) / np.float32(1000.0)


def _image_size_from_header(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG IHDR chunk, or None if the file is not a PNG."""
    if data.startswith(_PNG_SIGNATURE) and len(data) >= 24 and data[12:16] == b"IHDR":
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return None


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read and validate ``poses.txt``.

    Each non-blank line holds 16 whitespace-separated numbers, a row-major 4×4 camera-to-world pose. A line
    containing any ``nan``/``inf`` marks a frame whose tracking was lost and is accepted as is; a finite line
    must have the last row ``0 0 0 1`` and an orthonormal rotation with positive determinant.

    Args:
        path: the ``poses.txt`` file.

    Returns:
        ``(N, 4, 4)`` float64 ``world_T_cam``.

    Raises:
        SceneError: naming the file and the 1-based line number of the first bad line.
    """
    path = Path(path)
    raw = _read_bytes(path, "poses")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneError(f"{path}: not a text file") from None
    poses: list[np.ndarray] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) != 16:
            raise SceneError(
                f"{path} line {line_no}: expected 16 numbers (a row-major 4×4 pose), found {len(tokens)}"
            )
        try:
            values = [float(tok) for tok in tokens]
        except ValueError:
            bad = next(tok for tok in tokens if not _is_float(tok))
            raise SceneError(f"{path} line {line_no}: {bad!r} is not a number") from None
        pose = np.asarray(values, dtype=np.float64).reshape(4, 4)
        if np.isfinite(pose).all():
            _check_rigid(pose, f"{path} line {line_no}")
        poses.append(pose)
    if not poses:
        raise SceneError(f"{path}: contains no poses")
    return np.stack(poses)


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _check_rigid(pose_44: np.ndarray, where: str) -> None:
    last = pose_44[3]
    if np.abs(last - np.array([0.0, 0.0, 0.0, 1.0])).max() > LAST_ROW_TOL:
        raise SceneError(f"{where}: the last row of the pose must be 0 0 0 1, found {' '.join(f'{v:g}' for v in last)}")
    R = pose_44[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise SceneError(
            f"{where}: the rotation is not orthonormal (max abs(RᵀR − I) = {err:.3g} > {ORTHONORMAL_TOL:g})"
        )
    det = float(np.linalg.det(R))
    if det <= 0:
        raise SceneError(f"{where}: the rotation has determinant {det:.3g} (a reflection); expected +1")


def read_intrinsics(path: str | os.PathLike, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read and validate ``K.txt``.

    Args:
        path: a text file with a 3×3 matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        image_size: ``(width, height)``; if given, the principal point must lie inside the image
            (``-0.5 ≤ cx ≤ W − 0.5``, same for cy: pixel centres are at integer coordinates).

    Returns:
        ``(3, 3)`` float64 K.

    Raises:
        SceneError: naming the file, for a wrong shape, non-numbers, non-finite values, non-positive focal
            lengths, a last row other than ``0 0 1``, non-zero skew, or a principal point outside the image.
    """
    path = Path(path)
    text = _read_bytes(path, "intrinsics").decode("utf-8", errors="replace")
    rows = [line.split() for line in text.splitlines() if line.split()]
    try:
        values = [[float(tok) for tok in row] for row in rows]
    except ValueError:
        raise SceneError(f"{path}: expected a 3×3 matrix of numbers, found non-numeric text") from None
    if len(values) == 1 and len(values[0]) == 9:  # a single flattened line is accepted too
        values = [values[0][0:3], values[0][3:6], values[0][6:9]]
    if len(values) != 3 or any(len(row) != 3 for row in values):
        counts = "/".join(str(len(r)) for r in values) or "no"
        raise SceneError(f"{path}: expected a 3×3 matrix (3 lines of 3 numbers), found {len(values)} line(s) with {counts} numbers")
    K = np.asarray(values, dtype=np.float64)
    if not np.isfinite(K).all():
        raise SceneError(f"{path}: K contains NaN or inf")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{path}: focal lengths must be positive, found fx={fx:g} fy={fy:g}")
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-9:
        raise SceneError(f"{path}: the last row of K must be 0 0 1, found {' '.join(f'{v:g}' for v in K[2])}")
    if abs(K[0, 1]) > 1e-9 * fx or abs(K[1, 0]) > 1e-9 * fy:
        raise SceneError(f"{path}: K must have zero skew (K[0,1] = K[1,0] = 0), found {K[0, 1]:g}, {K[1, 0]:g}")
    if image_size is not None:
        width, height = image_size
        if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
            raise SceneError(
                f"{path}: principal point (cx={cx:g}, cy={cy:g}) lies outside the {width}×{height} image"
            )
    return K


# ----------------------------------------------------------------------------------------------------------------
# the whole scene


def _list_images(images_dir: Path) -> list[Path]:
    # trailing whitespace does not hide an image ("a.png " is listed, then refused by _check_name)
    files = [
        p
        for p in images_dir.iterdir()
        if not p.name.startswith(".") and Path(p.name.rstrip()).suffix.lower() in IMAGE_SUFFIXES and p.is_file()
    ]
    return sorted(files, key=lambda p: p.name)


def _check_name(images_dir: Path, name: str) -> None:
    """Image names go into space-separated keyframe index files (one line per keyframe) and JSON: no whitespace."""
    if any(c.isspace() for c in name):
        raise SceneError(
            f"{images_dir}: the image name {name!r} contains whitespace (a space, tab or line break); keyframe "
            "index files separate names by spaces and lines, so rename the file"
        )
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise SceneError(f"{images_dir}: the image name {name!r} is not valid UTF-8; rename the file") from None


def _name_list(names: Sequence[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def load_scene(
    path: str | os.PathLike,
    *,
    require_depth: bool = False,
    check_files: bool = True,
    max_frames: int | None = None,
    progress: bool = True,
) -> Scene:
    """Load and validate a scene folder.

    Args:
        path: the scene folder (``images/``, optional ``depth/``, ``poses.txt``, ``K.txt``).
        require_depth: fail if the scene has no ``depth/`` folder.
        check_files: decode every image and depth file of the (first ``max_frames``) frames up front, checking
            that none is truncated or corrupt, that all images share one size, and that every depth map is
            uint16 of its image's size. Without it only the first image is decoded (for the image size).
        max_frames: keep only the first ``max_frames`` frames (the whole scene is still checked for consistent
            counts and poses).
        progress: show a progress bar while ``check_files`` decodes the files (on a terminal only); False: never.

    Returns:
        The validated :class:`Scene`.

    Raises:
        SceneError: with a message naming the offending file (and line), for any defect listed in
            ``docs/scenes.md``.
        ValueError: if ``max_frames`` is not positive.
    """
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be a positive integer, got {max_frames}")
    root = Path(path)
    if not root.exists():
        raise SceneError(f"{root}: scene folder does not exist")
    if not root.is_dir():
        raise SceneError(f"{root}: expected a scene folder, found a file")
    image_paths = _scene_images(root / IMAGES_DIR)
    world_T_cam = _scene_poses(root / POSES_FILE, root / IMAGES_DIR, image_paths)
    K_path = root / K_FILE
    if not K_path.is_file():
        raise SceneError(f"{K_path}: missing K.txt (3×3 intrinsics)")
    depth_paths = _scene_depth(root / DEPTH_DIR, image_paths, require_depth)

    if max_frames is not None:
        image_paths = image_paths[:max_frames]
        world_T_cam = world_T_cam[:max_frames]
        if depth_paths is not None:
            depth_paths = depth_paths[:max_frames]

    first = image_paths[0]
    first_rgb = read_image_rgb(first)
    image_size = (int(first_rgb.shape[1]), int(first_rgb.shape[0]))
    K = read_intrinsics(K_path, image_size)

    if check_files:
        _check_all_files(image_paths, depth_paths, image_size, progress)
    elif depth_paths is not None:
        _check_first_depth(depth_paths[0], first, image_size)

    return Scene(
        root=root,
        names=[p.name for p in image_paths],
        image_paths=image_paths,
        depth_paths=depth_paths,
        world_T_cam=np.ascontiguousarray(world_T_cam, dtype=np.float64),
        K=K,
        image_size=image_size,
    )


def _check_first_depth(depth_path: Path, image_path: Path, image_size: tuple[int, int]) -> None:
    """Without ``check_files``: the first depth map's size, read from its header only, must be its image's.

    Args:
        depth_path: the first depth map; image_path: its image; image_size: that image's (width, height).

    Raises:
        SceneError: an unreadable file, or a depth map of another size.
    """
    data = _read_bytes(depth_path, "depth")
    size = _image_size_from_header(data)
    if size is not None and size != image_size:
        raise SceneError(
            f"{depth_path}: depth is {size[0]}×{size[1]} but its image {image_path.name} is "
            f"{image_size[0]}×{image_size[1]}"
        )


def _scene_images(images_dir: Path) -> list[Path]:
    """The images of a scene's ``images/`` folder, in sorted file-name order, with valid and unique names.

    Args:
        images_dir: the scene's ``images/`` folder.

    Returns:
        The image paths.

    Raises:
        SceneError: a missing or empty folder, a bad name, or two images with one stem.
    """
    if not images_dir.is_dir():
        raise SceneError(f"{images_dir}: missing images/ folder (expected images/*.png, *.jpg or *.jpeg)")
    image_paths = _list_images(images_dir)
    if not image_paths:
        raise SceneError(f"{images_dir}: no images (*.png, *.jpg, *.jpeg) found")
    stems: dict[str, str] = {}
    for p in image_paths:
        _check_name(images_dir, p.name)
        if p.stem in stems:
            raise SceneError(f"{images_dir}: two images share the name {p.stem!r} ({stems[p.stem]} and {p.name})")
        stems[p.stem] = p.name
    return image_paths


def _scene_poses(poses_path: Path, images_dir: Path, image_paths: list[Path]) -> np.ndarray:
    """The camera-to-world poses of ``poses.txt``, one per image.

    Args:
        poses_path: the scene's ``poses.txt``; images_dir, image_paths: its images (for the count check).

    Returns:
        (N, 4, 4) poses as :func:`read_poses` returns them.

    Raises:
        SceneError: a missing or bad file, or another count of poses than of images.
    """
    if not poses_path.is_file():
        raise SceneError(f"{poses_path}: missing poses.txt (one row-major 4×4 camera-to-world pose per line)")
    world_T_cam = read_poses(poses_path)
    if len(world_T_cam) != len(image_paths):
        raise SceneError(
            f"{poses_path}: has {len(world_T_cam)} poses but {images_dir} has {len(image_paths)} images "
            "(expected one pose per image, in sorted file-name order)"
        )
    return world_T_cam


def _scene_depth(depth_dir: Path, image_paths: list[Path], require_depth: bool) -> list[Path] | None:
    """The depth maps of a scene's ``depth/`` folder, one per image (``depth/<image stem>.png``).

    Args:
        depth_dir: the scene's ``depth/`` folder; image_paths: its images.
        require_depth: fail without a ``depth/`` folder.

    Returns:
        The depth paths in image order, or None when the scene has no ``depth/`` folder.

    Raises:
        SceneError: an image without depth map, or no ``depth/`` folder with ``require_depth``.
    """
    if not depth_dir.is_dir():
        if require_depth:
            raise SceneError(f"{depth_dir}: missing depth/ folder (ground-truth depth is required here)")
        return None
    by_stem = {
        p.stem: p for p in depth_dir.iterdir() if p.suffix.lower() == DEPTH_SUFFIX and not p.name.startswith(".")
    }
    missing = [p.name for p in image_paths if p.stem not in by_stem]
    if missing:
        raise SceneError(
            f"{depth_dir}: no depth map for {len(missing)} of {len(image_paths)} images: {_name_list(missing)} "
            "(expected depth/<image stem>.png)"
        )
    return [by_stem[p.stem] for p in image_paths]


def _check_all_files(image_paths: list[Path], depth_paths: list[Path] | None, image_size: tuple[int, int],
                     progress: bool = True) -> None:
    from videomvs.log import progress as progress_bar

    width, height = image_size
    frames = progress_bar(range(len(image_paths)), desc="checking scene files", unit="frame", disable=not progress,
                          leave=False)
    for i in frames:
        rgb = read_image_rgb(image_paths[i])
        if rgb.shape[:2] != (height, width):
            raise SceneError(
                f"{image_paths[i]}: image is {rgb.shape[1]}×{rgb.shape[0]} but {image_paths[0].name} is "
                f"{width}×{height} (all images must have one size)"
            )
        if depth_paths is not None:
            depth = read_depth_u16(depth_paths[i])
            if depth.shape != (height, width):
                raise SceneError(
                    f"{depth_paths[i]}: depth is {depth.shape[1]}×{depth.shape[0]} but its image "
                    f"{image_paths[i].name} is {width}×{height}"
                )

