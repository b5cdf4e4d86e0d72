"""ScanNet converter: synthetic .sens files written byte by byte with struct."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.convert.scannet import decode_depth_mm, read_sens_header
from videomvs.data.scene import load_scene, read_depth_u16, read_image_rgb
from videomvs.errors import ConfigError, SceneError

# depth camera 4x3, colour camera 8x6 with twice the focal length: H = K_c K_d^-1 maps
# (x, y) -> (2x + 0.2, 2y + 0.1) (offsets chosen so that no sample lands on a rounding tie)
K_DEPTH = np.array([[4.0, 0, 1.5, 0], [0, 4.0, 1.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
K_COLOR = np.array([[8.0, 0, 3.2, 0], [0, 8.0, 2.1, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
DW, DH, CW, CH = 4, 3, 8, 6


def color_image(k: int) -> np.ndarray:
    """RGB 6x8 image whose pixel (r, c) is (16 r, 16 c, 40 k): every pixel identifies its source position."""
    r, c = np.mgrid[0:CH, 0:CW]
    return np.stack([16 * r, 16 * c, np.full_like(r, 40 * k)], axis=-1).astype(np.uint8)


def depth_image(k: int) -> np.ndarray:
    return (1000 + 100 * k + np.arange(DW * DH).reshape(DH, DW)).astype(np.uint16)


def rot_z(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def pose(k: int) -> np.ndarray:
    if k == 1:
        return np.full((4, 4), -np.inf)  # tracking failed, as ScanNet stores it
    T = np.eye(4)
    T[:3, :3] = rot_z(90.0 * k)
    T[:3, 3] = (0.5 * k, -1.0, 2.0 + k)
    return T


def write_sens(path: Path, n_frames: int = 3, *, color_comp: int = 1, depth_shift: float = 1000.0,
               version: int = 4, truncate: int = 0) -> None:
    """Write a .sens file: header, then per frame pose, timestamps, sizes, colour bytes, depth bytes."""
    name = b"StructureSensor"
    buf = bytearray()
    buf += struct.pack("<I", version)
    buf += struct.pack("<Q", len(name)) + name
    for M in (K_COLOR, np.eye(4), K_DEPTH, np.eye(4)):
        buf += struct.pack("<16f", *M.astype(np.float32).ravel())
    buf += struct.pack("<ii", color_comp, 1)
    buf += struct.pack("<IIII", CW, CH, DW, DH)
    buf += struct.pack("<f", depth_shift)
    buf += struct.pack("<Q", n_frames)
    for k in range(n_frames):
        bgr = np.ascontiguousarray(color_image(k)[..., ::-1])
        ext = ".png" if color_comp == 1 else ".jpg"
        color = cv2.imencode(ext, bgr)[1].tobytes()
        depth = zlib.compress(depth_image(k).astype("<u2").tobytes())
        buf += struct.pack("<16f", *pose(k).astype(np.float32).ravel())
        buf += struct.pack("<QQQQ", 1000 * k, 1000 * k + 1, len(color), len(depth))
        buf += color + depth
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(bytes(buf[: len(buf) - truncate]))


def test_header_fields(tmp_path):
    write_sens(tmp_path / "a.sens", depth_shift=1000.0)
    h = read_sens_header(tmp_path / "a.sens")
    assert h.sensor_name == "StructureSensor"
    assert (h.color_size, h.depth_size, h.num_frames) == ((8, 6), (4, 3), 3)
    assert (h.color_compression, h.depth_compression) == ("png", "zlib_ushort")
    np.testing.assert_array_equal(h.K_depth_44, K_DEPTH)
    # header: 4 + 8 + 15 + 4*64 + 2*4 + 4*4 + 4 + 8 bytes
    assert h.frames_offset == 4 + 8 + 15 + 256 + 8 + 16 + 4 + 8


def test_convert_single_sens(tmp_path):
    src = tmp_path / "scans" / "scene0007_00" / "scene0007_00.sens"
    write_sens(src)
    out = tmp_path / "out"
    results = convert("scannet", src, out, ConvertOptions(), log=lambda s: None)
    assert [r.status for r in results] == ["converted"]
    scene_dir = out / "scene0007_00"
    scene = load_scene(scene_dir, require_depth=True)
    assert scene.names == ["000000.png", "000001.png", "000002.png"]
    assert scene.image_size == (DW, DH)  # colour written at the depth resolution
    np.testing.assert_array_equal(scene.K, K_DEPTH[:3, :3])
    # poses: frame 1 was -inf -> NaN row; the others are the float32 values
    assert not scene.pose_valid(1) and np.isnan(scene.world_T_cam[1]).all()
    for k in (0, 2):
        np.testing.assert_allclose(scene.world_T_cam[k], pose(k).astype(np.float32), atol=0)
    # depth unchanged (depth shift 1000 = mm)
    for k in range(3):
        np.testing.assert_array_equal(read_depth_u16(scene.depth_paths[k]), depth_image(k))
    # colour: depth pixel x samples colour column rint((2x + 0.2) * 7/8) = rint(0.175, 1.925, 3.675, 5.425)
    # (the official grid_sample positions), row rint((2y + 0.1) * 5/6) = rint(0.083, 1.75, 3.417)
    img = read_image_rgb(scene.image_paths[2])
    cols, rows = [0, 2, 4, 5], [0, 2, 3]
    expected = color_image(2)[np.ix_(rows, cols)]
    np.testing.assert_array_equal(img, expected)
    info = json.loads((scene_dir / "conversion.json").read_text())
    assert info["invalid_poses"] == 1 and info["frames"] == 3
    assert "depth intrinsics" in info["intrinsics_source"]


def test_exact_warp_and_depth_shift(tmp_path):
    from videomvs.convert.scannet import warp_color_to_depth

    warped = warp_color_to_depth(color_image(0), K_COLOR[:3, :3], K_DEPTH[:3, :3], (DW, DH), official=False)
    # exact positions (2x + 0.2, 2y + 0.1) -> columns 0 2 4 6, rows 0 2 4
    np.testing.assert_array_equal(warped, color_image(0)[np.ix_([0, 2, 4], [0, 2, 4, 6])])
    write_sens(tmp_path / "b.sens", depth_shift=500.0)  # 500 units per metre -> mm = 2 * raw
    h = read_sens_header(tmp_path / "b.sens")
    raw = np.array([[0, 1, 600, 32000]], dtype="<u2")
    h2 = type(h)(**{**h.__dict__, "depth_size": (4, 1)})
    np.testing.assert_array_equal(decode_depth_mm(zlib.compress(raw.tobytes()), h2, "x"), [[0, 2, 1200, 64000]])


def test_frame_skip_size_and_jpeg(tmp_path):
    src = tmp_path / "scene0001_02.sens"
    write_sens(src, n_frames=5, color_comp=2)
    out = tmp_path / "out"
    convert("scannet", src, out, ConvertOptions(frame_skip=2, size=(2, 3)), log=lambda s: None)
    scene = load_scene(out / "scene0001_02", require_depth=True)
    assert scene.names == ["000000.png", "000002.png", "000004.png"]
    assert scene.image_size == (2, 3)
    np.testing.assert_allclose(scene.K, [[2.0, 0, 0.75], [0, 4.0, 1.0], [0, 0, 1]])  # fx, cx * 2/4
    np.testing.assert_allclose(scene.world_T_cam[1], pose(2).astype(np.float32))
    # nearest depth resize keeps values that exist in the source frame
    d = read_depth_u16(scene.depth_paths[2])
    assert d.shape == (3, 2) and set(d.ravel()) <= set(depth_image(4).ravel())


def test_split_file_and_resume(tmp_path):
    scans = tmp_path / "scans"
    for name in ("scene0000_00", "scene0000_01", "scene0002_00"):
        write_sens(scans / name / f"{name}.sens", n_frames=2)
    split = tmp_path / "scannetv2_val.txt"
    split.write_text("scene0000_01\nscene0002_00\nscene0999_00\n")
    out = tmp_path / "out"
    lines: list[str] = []
    res = convert("scannet", scans, out, ConvertOptions(split_file=split), log=lines.append)
    assert [(r.name, r.status) for r in res] == [("scene0000_01", "converted"), ("scene0002_00", "converted")]
    assert sorted(p.name for p in out.iterdir()) == ["scene0000_01", "scene0002_00"]
    mtime = (out / "scene0002_00" / "poses.txt").stat().st_mtime_ns
    res = convert("scannet", scans, out, ConvertOptions(split_file=split), log=lines.append)
    assert [r.status for r in res] == ["skipped", "skipped"]
    assert (out / "scene0002_00" / "poses.txt").stat().st_mtime_ns == mtime
    with pytest.raises(ConfigError, match="other settings"):
        convert("scannet", scans, out, ConvertOptions(split_file=split, frame_skip=2), log=lines.append)


@pytest.mark.parametrize("defect, message", [
    (dict(truncate=5), "truncated"),
    (dict(version=3), "version"),
])
def test_malformed_sens(tmp_path, defect, message):
    src = tmp_path / "scene0003_00.sens"
    write_sens(src, **defect)
    out = tmp_path / "out"
    with pytest.raises(SceneError, match=message) as err:
        convert("scannet", src, out, ConvertOptions(), log=lambda s: None)
    assert "scene0003_00.sens" in str(err.value)
    assert not out.exists() or list(out.iterdir()) == []  # neither a scene nor a partial folder is left
