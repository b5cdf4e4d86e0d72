"""Record3D (iOS) ``.r3d`` export: a zip archive of ``metadata`` and ``rgbd/N.jpg``, ``rgbd/N.depth``, ``rgbd/N.conf``.

* ``metadata``: JSON. ``K``: the 3×3 intrinsics of the colour images, 9 numbers in **column-major** order
  (``[fx, 0, 0, 0, fy, 0, cx, cy, 1]``); ``w``, ``h``: the colour image size; ``dw``, ``dh``: the depth map size;
  ``fps``; ``poses``: one ``[qx, qy, qz, qw, tx, ty, tz]`` per frame, the **camera-to-world** pose of ARKit's
  camera (quaternion scalar part last; ARKit camera axes +y up, looking down −z), converted with
  :func:`videomvs.convert.capture.arkit_to_opencv`; optional ``perFrameIntrinsicCoeffs`` (``fx fy cx cy`` per frame)
  and ``frameTimestamps``.
* ``rgbd/N.jpg``: frame N's colour image (frames without one are skipped and counted).
* ``rgbd/N.depth``: ``dh × dw`` float32 metres, compressed: Record3D writes LZFSE (Apple's codec, read with the
  ``pyliblzfse`` package); LZ4 frames (``lz4`` package) are read too. The codec is recognised by its magic bytes.
  Resized (nearest) to the colour image; NaN/inf/≤ 0 become 0 (no value).
* ``rgbd/N.conf``: ``dh × dw`` uint8 ARKit confidence 0/1/2, same compression; pixels below ``--min-confidence``
  are dropped.

SRC is the ``.r3d`` file, or a folder holding the unpacked ``metadata`` and ``rgbd/``.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from videomvs.convert.capture import aligned_depth, arkit_to_opencv, confidence_note, keep_frames, numbers, skipped_note
from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    common_intrinsics,
    frame_name,
    make_K,
    pose_from_rt,
    rotation_from_quaternion,
)
from videomvs.errors import MissingDependencyError, SceneError
from videomvs.formats.scene import metres_to_mm

OPTION_NAMES = ("min_confidence", "max_fps")
LZFSE_MAGICS = (b"bvx2", b"bvx1", b"bvxn", b"bvx-", b"bvx$")
LZ4_FRAME_MAGIC = b"\x04\x22\x4d\x18"


class Archive:
    """The members of a ``.r3d`` file (a zip) or of an unpacked folder, read by name; errors name the file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._zip: zipfile.ZipFile | None = None
        if self.path.is_file():
            try:
                self._zip = zipfile.ZipFile(self.path)
            except (zipfile.BadZipFile, OSError) as exc:
                raise SceneError(f"{self.path}: not a Record3D .r3d archive (a zip file): {exc}") from None
        self.names = set(self._zip.namelist()) if self._zip is not None else {
            str(p.relative_to(self.path)) for p in self.path.rglob("*") if p.is_file()}

    def read(self, name: str) -> bytes:
        """The bytes of member ``name``; SceneError naming the archive and member when missing or damaged."""
        where = f"{self.path}: {name}" if self._zip is not None else str(self.path / name)
        if name not in self.names:
            raise SceneError(f"{where}: missing")
        try:
            return self._zip.read(name) if self._zip is not None else (self.path / name).read_bytes()
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
            raise SceneError(f"{where}: damaged or truncated ({exc})") from None

    def where(self, name: str) -> str:
        """How errors name member ``name``."""
        return f"{self.path}: {name}" if self._zip is not None else str(self.path / name)


def decompress(data: bytes, expected: int, where: str) -> bytes:
    """Decompress a depth or confidence member (LZFSE or LZ4, by magic bytes) to exactly ``expected`` bytes."""
    if data[:4] in LZFSE_MAGICS:
        try:
            import liblzfse
        except ImportError as exc:
            raise MissingDependencyError(f'{where} is LZFSE-compressed: pip install "videomvs[capture]" '
                                         f"(pyliblzfse) [{exc}]") from exc
        decode: Callable[[bytes], bytes] = liblzfse.decompress
    else:
        try:
            import lz4.block
            import lz4.frame
        except ImportError as exc:
            raise MissingDependencyError(f'{where} is LZ4-compressed: pip install "videomvs[capture]" (lz4) '
                                         f"[{exc}]") from exc
        decode = lz4.frame.decompress if data[:4] == LZ4_FRAME_MAGIC else (
            lambda d: lz4.block.decompress(d, uncompressed_size=expected))
    try:
        raw = decode(data)
    except Exception as exc:  # the codecs raise their own error types (liblzfse.error, LZ4FrameError, ...)
        raise SceneError(f"{where}: cannot decompress ({type(exc).__name__}: {exc}); the file is damaged or "
                         "truncated") from None
    if len(raw) != expected:
        raise SceneError(f"{where}: decompressed to {len(raw)} bytes, expected {expected} (dw × dh of metadata)")
    return raw


def read_metadata(archive: Archive) -> dict[str, Any]:
    """The ``metadata`` JSON, shape-checked; SceneError naming the archive."""
    import json

    where = archive.where("metadata")
    try:
        meta = json.loads(archive.read("metadata").decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise SceneError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise SceneError(f"{where}: expected a JSON object")
    for key in ("K", "w", "h", "dw", "dh", "poses"):
        if key not in meta:
            raise SceneError(f"{where}: no {key!r} (expected K, w, h, dw, dh, poses)")
    for key in ("w", "h", "dw", "dh"):
        if isinstance(meta[key], bool) or not isinstance(meta[key], int) or meta[key] < 1:
            raise SceneError(f"{where}: {key!r} must be a positive integer, found {meta[key]!r}")
    if not isinstance(meta["poses"], list) or not meta["poses"]:
        raise SceneError(f"{where}: 'poses' must be a non-empty list of [qx, qy, qz, qw, tx, ty, tz]")
    return meta


def _pose(values: Any, where: str) -> np.ndarray | None:
    """OpenCV-axes camera-to-world of one ``[qx, qy, qz, qw, tx, ty, tz]`` entry; None when not finite."""
    qx, qy, qz, qw, tx, ty, tz = numbers(values, 7, where, "poses", finite=False)
    if not all(np.isfinite((qx, qy, qz, qw, tx, ty, tz))):
        return None
    return arkit_to_opencv(pose_from_rt(rotation_from_quaternion(qw, qx, qy, qz, where=where), (tx, ty, tz)))


def _intrinsics(meta: dict[str, Any], where: str) -> tuple[np.ndarray, str | None]:
    size = (meta["w"], meta["h"])
    coeffs = meta.get("perFrameIntrinsicCoeffs")
    if isinstance(coeffs, list) and coeffs:
        Ks = [make_K(*numbers(c, 4, where, "perFrameIntrinsicCoeffs")) for c in coeffs]
        K, _, note = common_intrinsics(Ks, [size] * len(Ks), where)
        return K, note
    return numbers(meta["K"], 9, where, "K").reshape(3, 3).T, None  # stored column-major


def _open(path: Path, options: ConvertOptions) -> SceneSource:
    archive = Archive(path)
    meta = read_metadata(archive)
    where = archive.where("metadata")
    K, note = _intrinsics(meta, where)
    size, dsize = (meta["w"], meta["h"]), (meta["dw"], meta["dh"])
    poses = [_pose(p, f"{where} (poses[{i}])") for i, p in enumerate(meta["poses"])]
    fps = float(meta.get("fps") or 0) or None
    no_pose = sum(p is None for p in poses)
    no_image = sum(p is not None and f"rgbd/{i}.jpg" not in archive.names for i, p in enumerate(poses))
    usable = [i for i, p in enumerate(poses) if p is not None and f"rgbd/{i}.jpg" in archive.names]
    if not usable:
        raise SceneError(f"{path}: no frame has both a pose and an image (rgbd/N.jpg)")
    has_depth = any(f"rgbd/{i}.depth" in archive.names for i in usable)
    times = [i / fps for i in usable] if fps else None
    notes = skipped_note(no_pose, "have no valid pose") + skipped_note(no_image, "have no image") + (
        [note] if note else [])

    def frames(skip: int) -> Iterator[Frame]:
        for k in keep_frames(usable, times, skip, options.max_fps):
            i = usable[k]
            image = _image(archive, f"rgbd/{i}.jpg", size)
            depth = _depth(archive, i, dsize, size, options.min_confidence) if has_depth else None
            yield Frame(frame_name(i), image, depth, poses[i])

    info = {
        "intrinsics_source": "metadata K (column-major, for w x h)" if note is None else "perFrameIntrinsicCoeffs",
        "axes": "metadata poses [qx qy qz qw tx ty tz] (camera-to-world, ARKit camera axes) · diag(1, -1, -1, 1)",
        "depth_source": f"rgbd/N.depth (float32 m, {dsize[0]}x{dsize[1]}), resized nearest; "
                        + confidence_note(options.min_confidence) if has_depth else None,
        "frames_without_pose": no_pose,
        "frames_without_image": no_image,
        "notes": notes,
    }
    return SceneSource(name=path.stem if path.is_file() else path.resolve().name, source=path, K_33=K,
                       image_size=size, has_depth=has_depth, num_frames=len(usable), frames=frames, info=info)


def _image(archive: Archive, name: str, size: tuple[int, int]) -> np.ndarray:
    """Decode a member JPEG with the scene reader's decoder (it refuses truncated and corrupt JPEG data)."""
    import cv2

    from videomvs.data.scene import _decode  # the one image decoder (truncation and libjpeg warnings checked)

    bgr = _decode(Path(archive.where(name)), archive.read(name), cv2.IMREAD_COLOR)
    if bgr.shape[:2] != (size[1], size[0]) or bgr.ndim != 3:
        raise SceneError(f"{archive.where(name)}: image is {bgr.shape[1]}x{bgr.shape[0]}, metadata says "
                         f"{size[0]}x{size[1]}")
    return np.ascontiguousarray(bgr[..., ::-1])


def _depth(archive: Archive, i: int, dsize: tuple[int, int], size: tuple[int, int], min_confidence: int
           ) -> np.ndarray:
    """Frame ``i``'s depth in mm aligned to the colour image (empty without a member), confidence-masked."""
    name = f"rgbd/{i}.depth"
    if name not in archive.names:
        return np.zeros((size[1], size[0]), np.uint16)
    n = dsize[0] * dsize[1]
    depth_m = np.frombuffer(decompress(archive.read(name), 4 * n, archive.where(name)), np.float32)
    depth_mm = metres_to_mm(np.where(depth_m > 0, depth_m, 0).reshape(dsize[1], dsize[0]))
    conf, conf_name = None, f"rgbd/{i}.conf"
    if conf_name in archive.names:
        raw = decompress(archive.read(conf_name), n, archive.where(conf_name))
        conf = np.frombuffer(raw, np.uint8).reshape(dsize[1], dsize[0])
    return aligned_depth(depth_mm, conf, size, min_confidence, archive.where(conf_name if conf is not None else name))


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """SRC is a ``.r3d`` file or an unpacked one (a folder with ``metadata`` and ``rgbd/``), written to OUT."""
    src = Path(src)
    if src.is_dir() and not (src / "metadata").is_file():
        raise SceneError(f"{src}: no 'metadata' file (expected a Record3D .r3d file or its unpacked folder)")
    if not src.exists():
        raise SceneError(f"{src}: no such file (expected a Record3D .r3d export)")
    name = src.stem if src.is_file() else src.resolve().name
    return [Candidate(name, src, lambda: _open(src, options))]
