"""ScanNet: read ``.sens`` files (the SensorData binary format of ScanNet v2) directly.

Layout of a ``.sens`` file (little endian), as documented by ScanNet's SensorData reader:

header::

    uint32  version (4)
    uint64  n, then n bytes: sensor name
    float32[16]  colour intrinsics (4×4, row major), colour extrinsics, depth intrinsics, depth extrinsics
    int32   colour compression (-1 unknown, 0 raw, 1 png, 2 jpeg)
    int32   depth compression (-1 unknown, 0 raw_ushort, 1 zlib_ushort, 2 occi_ushort)
    uint32  colour width, colour height, depth width, depth height
    float32 depth shift (raw depth units per metre; 1000 = millimetres)
    uint64  number of frames

then per frame::

    float32[16]  camera-to-world pose (row major; -inf entries when tracking failed)
    uint64  colour timestamp, depth timestamp, colour byte count, depth byte count
    bytes   compressed colour, compressed depth

(IMU data may follow the frames; it is not read.) As the official exporter does, the colour image is warped into
the depth camera (homography ``K_colour · K_depth⁻¹``, nearest sampling) so that the written images have the
depth resolution and ``K.txt`` is the depth intrinsics. Frames with invalid poses are kept, with a NaN pose.
Official split lists: ``scannetv2_train.txt``, ``scannetv2_val.txt`` (and ``scannetv2_test.txt``) from ScanNet's
``Tasks/Benchmark`` folder, one scene id (``scene0000_00``) per line; pass one with ``--split-file``.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

import numpy as np

from videomvs.convert.common import (
    Candidate,
    ConvertOptions,
    Frame,
    SceneSource,
    frame_name,
    sanitize_pose,
)
from videomvs.errors import SceneError

OPTION_NAMES: tuple[str, ...] = ()
COLOR_COMPRESSION = {-1: "unknown", 0: "raw", 1: "png", 2: "jpeg"}
DEPTH_COMPRESSION = {-1: "unknown", 0: "raw_ushort", 1: "zlib_ushort", 2: "occi_ushort"}
SENS_VERSION = 4
_FRAME_HEADER = struct.Struct("<16f4Q")


@dataclass(frozen=True)
class SensHeader:
    """The header of a ``.sens`` file.

    Attributes:
        sensor_name: recorded sensor name.
        K_color_44, K_depth_44: 4×4 intrinsics (float64 copies of the stored float32).
        extrinsic_color_44, extrinsic_depth_44: 4×4 extrinsics as stored.
        color_compression, depth_compression: names from the compression tables.
        color_size, depth_size: ``(width, height)``.
        depth_shift: raw depth units per metre.
        num_frames: number of frames.
        frames_offset: byte offset of the first frame.
    """

    sensor_name: str
    K_color_44: np.ndarray
    extrinsic_color_44: np.ndarray
    K_depth_44: np.ndarray
    extrinsic_depth_44: np.ndarray
    color_compression: str
    depth_compression: str
    color_size: tuple[int, int]
    depth_size: tuple[int, int]
    depth_shift: float
    num_frames: int
    frames_offset: int


def _read_exact(fh: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = fh.read(n)
    if len(data) != n:
        raise SceneError(f"{path}: file is truncated while reading {what} "
                         f"(needed {n} bytes at offset {fh.tell() - len(data)}, found {len(data)})")
    return data


def read_sens_header(path: Path) -> SensHeader:
    """Parse the header of a ScanNet ``.sens`` file; SceneError naming the file when it is malformed."""
    path = Path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise SceneError(f"{path}: cannot open ({exc.strerror or exc})") from None
    with fh:
        (version,) = struct.unpack("<I", _read_exact(fh, 4, path, "the version"))
        if version != SENS_VERSION:
            raise SceneError(f"{path}: not a ScanNet .sens file of version {SENS_VERSION} (version field = {version})")
        (name_len,) = struct.unpack("<Q", _read_exact(fh, 8, path, "the sensor name length"))
        if name_len > 4096:
            raise SceneError(f"{path}: implausible sensor name length {name_len}; not a .sens file?")
        sensor_name = _read_exact(fh, name_len, path, "the sensor name").decode("utf-8", "replace")
        mats = np.frombuffer(_read_exact(fh, 4 * 16 * 4, path, "the calibration"), dtype="<f4")
        mats = mats.astype(np.float64).reshape(4, 4, 4)
        c_comp, d_comp, cw, ch, dw, dh, shift, n_frames = struct.unpack(
            "<iiIIIIfQ", _read_exact(fh, 4 * 6 + 4 + 8, path, "the image sizes and frame count"))
        offset = fh.tell()
    if c_comp not in COLOR_COMPRESSION or d_comp not in DEPTH_COMPRESSION:
        raise SceneError(f"{path}: unknown compression types (colour {c_comp}, depth {d_comp})")
    if min(cw, ch, dw, dh) == 0:
        raise SceneError(f"{path}: zero image size in the header (colour {cw}x{ch}, depth {dw}x{dh})")
    if not shift > 0:
        raise SceneError(f"{path}: depth shift must be positive, found {shift}")
    return SensHeader(
        sensor_name=sensor_name,
        K_color_44=mats[0], extrinsic_color_44=mats[1], K_depth_44=mats[2], extrinsic_depth_44=mats[3],
        color_compression=COLOR_COMPRESSION[c_comp], depth_compression=DEPTH_COMPRESSION[d_comp],
        color_size=(cw, ch), depth_size=(dw, dh), depth_shift=float(shift), num_frames=int(n_frames),
        frames_offset=offset,
    )


def decode_color(data: bytes, header: SensHeader, where: str) -> np.ndarray:
    """Decode one frame's colour bytes into H×W×3 uint8 RGB at the header's colour size."""
    import cv2

    w, h = header.color_size
    if header.color_compression in ("jpeg", "png"):
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise SceneError(f"{where}: cannot decode the {header.color_compression} colour image")
        image = image[..., ::-1]
    elif header.color_compression == "raw":
        if len(data) != w * h * 3:
            raise SceneError(f"{where}: raw colour has {len(data)} bytes, expected {w * h * 3}")
        image = np.frombuffer(data, np.uint8).reshape(h, w, 3)
    else:
        raise SceneError(f"{where}: unsupported colour compression {header.color_compression!r}")
    if image.shape[:2] != (h, w):
        raise SceneError(f"{where}: colour image is {image.shape[1]}x{image.shape[0]}, header says {w}x{h}")
    return np.ascontiguousarray(image)


def decode_depth_mm(data: bytes, header: SensHeader, where: str) -> np.ndarray:
    """Decode one frame's depth bytes into H×W uint16 millimetres (using the header's depth shift)."""
    w, h = header.depth_size
    if header.depth_compression == "zlib_ushort":
        try:
            data = zlib.decompress(data)
        except zlib.error as exc:
            raise SceneError(f"{where}: corrupt zlib depth data ({exc})") from None
    elif header.depth_compression != "raw_ushort":
        raise SceneError(f"{where}: unsupported depth compression {header.depth_compression!r}")
    if len(data) != w * h * 2:
        raise SceneError(f"{where}: depth has {len(data)} bytes, expected {w * h * 2} for {w}x{h} uint16")
    raw = np.frombuffer(data, dtype="<u2").reshape(h, w)
    if header.depth_shift == 1000.0:
        return raw.astype(np.uint16)
    mm = np.round(raw.astype(np.float64) * (1000.0 / header.depth_shift))
    return np.clip(mm, 0, 65535).astype(np.uint16)


class ColorToDepthWarp:
    """Resample colour images into the depth camera's pixel grid (nearest neighbour, black outside).

    Depth pixel ``(x, y)`` (integer centres) maps to the colour position ``H·(x, y, 1)`` with
    ``H = K_colour · K_depth⁻¹`` (same optical centre and orientation assumed, as the official exporter does).
    With ``official=True`` the colour position is additionally multiplied by ``(W_c − 1)/W_c`` and
    ``(H_c − 1)/H_c``, which is what the official exporter's ``grid_sample(align_corners=True)`` with a
    ``(x − W/2)/(W/2)`` normalisation effectively samples (at most one colour pixel at the far edge).
    The sampling positions are computed once; calling the object warps one image.

    Args:
        K_color_33, K_depth_33: intrinsics.
        color_size: ``(width, height)`` of the colour images.
        depth_size: ``(width, height)`` of the depth image.
        official: reproduce the official sampling positions.
    """

    def __init__(self, K_color_33: np.ndarray, K_depth_33: np.ndarray, color_size: tuple[int, int],
                 depth_size: tuple[int, int], *, official: bool = True):
        wc, hc = color_size
        wd, hd = depth_size
        H = np.asarray(K_color_33, np.float64) @ np.linalg.inv(np.asarray(K_depth_33, np.float64))
        xs, ys = np.meshgrid(np.arange(wd, dtype=np.float64), np.arange(hd, dtype=np.float64))
        pts = H @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
        u = pts[0] / pts[2]  # the third row of K_colour · K_depth⁻¹ is (0, 0, 1): pts[2] == 1
        v = pts[1] / pts[2]
        if official:
            u = u * (wc - 1) / wc
            v = v * (hc - 1) / hc
        ui = np.rint(u).astype(np.int64)
        vi = np.rint(v).astype(np.int64)
        self.inside = (ui >= 0) & (ui < wc) & (vi >= 0) & (vi < hc)
        self.flat_index = vi[self.inside] * wc + ui[self.inside]
        self.color_size = (wc, hc)
        self.depth_size = (wd, hd)

    def __call__(self, color_rgb: np.ndarray) -> np.ndarray:
        """Hc×Wc×3 uint8 colour -> Hd×Wd×3 uint8 in the depth camera."""
        wc, hc = self.color_size
        if color_rgb.shape[:2] != (hc, wc):
            raise ValueError(f"colour image is {color_rgb.shape[1]}x{color_rgb.shape[0]}, expected {wc}x{hc}")
        wd, hd = self.depth_size
        out = np.zeros((hd * wd, 3), np.uint8)
        out[self.inside] = color_rgb.reshape(-1, 3)[self.flat_index]
        return out.reshape(hd, wd, 3)


def warp_color_to_depth(color_rgb: np.ndarray, K_color_33: np.ndarray, K_depth_33: np.ndarray,
                        depth_size: tuple[int, int], *, official: bool = True) -> np.ndarray:
    """Warp one colour image into the depth camera; see :class:`ColorToDepthWarp`.

    Returns:
        Hd×Wd×3 uint8.
    """
    hc, wc = color_rgb.shape[:2]
    return ColorToDepthWarp(K_color_33, K_depth_33, (wc, hc), depth_size, official=official)(color_rgb)


def iter_sens_frames(path: Path, header: SensHeader, frame_skip: int = 1) -> Iterator[Frame]:
    """Stream the kept frames of a ``.sens`` file, decoding only those (skipped ones are seeked over).

    Yields:
        :class:`Frame` at the depth resolution: colour warped into the depth camera, depth in mm, the pose
        (NaN when invalid), named after the source frame index.
    """
    warp = ColorToDepthWarp(header.K_color_44[:3, :3], header.K_depth_44[:3, :3], header.color_size,
                            header.depth_size)
    with open(path, "rb") as fh:
        fh.seek(header.frames_offset)
        for index in range(header.num_frames):
            where = f"{path} frame {index}"
            values = _FRAME_HEADER.unpack(_read_exact(fh, _FRAME_HEADER.size, path, f"frame {index}'s header"))
            pose = np.array(values[:16], dtype=np.float64).reshape(4, 4)
            color_bytes, depth_bytes = values[18], values[19]
            if index % frame_skip:
                fh.seek(color_bytes + depth_bytes, 1)
                continue
            color_data = _read_exact(fh, color_bytes, path, f"frame {index}'s colour")
            depth_data = _read_exact(fh, depth_bytes, path, f"frame {index}'s depth")
            depth_mm = decode_depth_mm(depth_data, header, where)
            color = decode_color(color_data, header, where)
            color = warp(color)
            yield Frame(frame_name(index), color, depth_mm, sanitize_pose(pose))
        # a frame count larger than the file is caught by _read_exact; check we really saw the last frame
        if fh.tell() > path.stat().st_size:
            raise SceneError(f"{path}: file is truncated (the header announces {header.num_frames} frames)")


def open_sens(path: Path, name: str) -> SceneSource:
    """Open a ``.sens`` file as a :class:`SceneSource` (reads only the header)."""
    header = read_sens_header(path)
    K_depth = header.K_depth_44[:3, :3].copy()
    info = {
        "intrinsics_source": "depth intrinsics from the .sens header (colour warped into the depth camera)",
        "depth_source": f".sens depth ({header.depth_compression}), depth shift {header.depth_shift:g} per metre",
        "sensor_name": header.sensor_name,
        "source_color_size": list(header.color_size),
        "K_color": header.K_color_44[:3, :3].tolist(),
        "notes": [],
    }
    return SceneSource(
        name=name, source=path, K_33=K_depth, image_size=header.depth_size, has_depth=True,
        num_frames=header.num_frames, frames=lambda skip: iter_sens_frames(path, header, skip), info=info,
    )


def discover(src: Path, options: ConvertOptions) -> list[Candidate]:
    """Find ``.sens`` files: SRC is one ``.sens`` file, one scene folder, or a ``scans/`` folder of scenes.

    The scene name is the file's stem (``scene0000_00``).
    """
    src = Path(src)
    if src.is_file():
        if src.suffix != ".sens":
            raise SceneError(f"{src}: expected a ScanNet .sens file")
        files = [src]
    elif src.is_dir():
        files = sorted(src.glob("*.sens")) or sorted(src.glob("*/*.sens"))
        if not files:
            raise SceneError(f"{src}: no .sens files in it or in its sub-folders (expected scans/sceneXXXX_XX/sceneXXXX_XX.sens)")
    else:
        raise SceneError(f"{src}: no such file or folder")
    return [Candidate(f.stem, f, (lambda f=f: open_sens(f, f.stem))) for f in files]
