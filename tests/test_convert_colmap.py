"""COLMAP text-model converter: world-to-camera quaternions, half-pixel shift, scale, distortion, depth folder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16, read_image_rgb
from videomvs.errors import ConfigError, SceneError

S = math.sqrt(0.5)
W, H = 16, 12


def write_project(root: Path, camera_line: str = f"1 PINHOLE {W} {H} 20 21 8 6") -> None:
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "images").mkdir()
    (root / "sparse" / "0" / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"{camera_line}\n")
    # frame10: rotation about y by 90 degrees, q = (cos 45, 0, sin 45, 0), t = (1, 2, 3); frame2: identity
    (root / "sparse" / "0" / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"7 {S} 0 {S} 0 1 2 3 1 frame10.png\n"
        "1.5 2.5 -1 3.0 4.0 17\n"
        "3 1 0 0 0 0 0 -4 1 frame2.png\n"
        "\n")
    for k, name in enumerate(["frame2.png", "frame10.png", "frame11.png"]):  # frame11 is not registered
        img = np.zeros((H, W, 3), np.uint8)
        img[:, :, 1] = 40 * (k + 1)
        img[:, W // 2:, 2] = 255  # red right half (BGR on disk)
        cv2.imwrite(str(root / "images" / name), img)


def test_poses_intrinsics_scale_and_order(tmp_path):
    write_project(tmp_path / "capture")
    out = tmp_path / "scene"
    convert("colmap", tmp_path / "capture", out, ConvertOptions(scale=2.0), log=lambda s: None)
    scene = load_scene(out)  # capture formats write OUT itself
    assert scene.depth_paths is None
    assert scene.names == ["000000.png", "000001.png"]  # frame2, frame10 in natural order; frame11 unregistered
    info = json.loads((out / "conversion.json").read_text())
    assert info["source_files"] == [["000000", "frame2.png"], ["000001", "frame10.png"]]
    # COLMAP's cx, cy (top-left pixel centre at 0.5) minus 0.5
    np.testing.assert_allclose(scene.K, [[20, 0, 7.5], [0, 21, 5.5], [0, 0, 1]])
    # frame10: R_cw = rot_y(90) = [[0,0,1],[0,1,0],[-1,0,0]]; centre C = -R_cw^T t = (3, -2, -1), times scale 2
    R_cw = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float)
    T = scene.world_T_cam[1]
    np.testing.assert_allclose(T[:3, :3], R_cw.T, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], (6, -4, -2), atol=1e-12)
    # frame2: identity rotation, t = (0, 0, -4) -> centre (0, 0, 4) * 2
    np.testing.assert_allclose(scene.world_T_cam[0][:3, 3], (0, 0, 8))
    img = read_image_rgb(scene.image_paths[1])
    assert tuple(img[0, 0]) == (0, 80, 0) and tuple(img[0, -1]) == (255, 80, 0)


def test_depth_dir_and_no_half_pixel(tmp_path):
    write_project(tmp_path)
    depth_dir = tmp_path / "depth_in"
    depth_dir.mkdir()
    for name in ("frame2", "frame10"):
        d = np.zeros((H // 2, W // 2), np.uint16)  # half resolution, upsampled with nearest
        d[0, 0] = 1234
        cv2.imwrite(str(depth_dir / f"{name}.png"), d)
    np.save(depth_dir / "unused.npy", np.zeros((2, 2)))
    out = tmp_path / "out"
    convert("colmap", tmp_path, out, ConvertOptions(depth_dir=depth_dir, half_pixel=False), log=lambda s: None)
    scene = load_scene(out, require_depth=True)
    np.testing.assert_allclose(scene.K, [[20, 0, 8], [0, 21, 6], [0, 0, 1]])
    d = read_depth_u16(scene.depth_paths[0])
    assert d.shape == (H, W) and (d[:2, :2] == 1234).all() and d[2:, :].max() == 0


def test_distortion_ignored_or_undistorted(tmp_path):
    write_project(tmp_path / "a", f"1 OPENCV {W} {H} 20 20 8 6 -0.3 0.1 0 0")
    lines: list[str] = []
    convert("colmap", tmp_path / "a", tmp_path / "out_a", ConvertOptions(), log=lines.append)
    assert any("distortion coefficients" in line and "ignored" in line for line in lines)
    raw = read_image_rgb(tmp_path / "out_a" / "images" / "000000.png")
    convert("colmap", tmp_path / "a", tmp_path / "out_b", ConvertOptions(undistort=True), log=lines.append)
    und = read_image_rgb(tmp_path / "out_b" / "images" / "000000.png")
    np.testing.assert_array_equal(raw, read_image_rgb(tmp_path / "a" / "images" / "frame2.png"))
    assert np.any(und != raw)  # pixels moved (barrel distortion removed)


def test_errors(tmp_path):
    write_project(tmp_path / "p", f"1 FISHEYE_X {W} {H} 1 2 3")
    with pytest.raises(SceneError, match=r"cameras\.txt:3: camera model FISHEYE_X is not supported"):
        convert("colmap", tmp_path / "p", tmp_path / "o", ConvertOptions(), log=lambda s: None)
    binary = tmp_path / "bin" / "sparse" / "0"
    binary.mkdir(parents=True)
    (binary / "cameras.bin").write_bytes(b"\0")
    with pytest.raises(SceneError, match="model_converter"):
        convert("colmap", tmp_path / "bin", tmp_path / "o", ConvertOptions(), log=lambda s: None)
    write_project(tmp_path / "q")
    with pytest.raises(ConfigError, match="--rendered-depth"):
        convert("colmap", tmp_path / "q", tmp_path / "o", ConvertOptions(rendered_depth=tmp_path), log=lambda s: None)
    txt = tmp_path / "q" / "sparse" / "0" / "images.txt"
    txt.write_text(txt.read_text().replace(f"7 {S} 0 {S} 0 1 2 3 1", "7 x 0 0 0 1 2 3 1"))
    with pytest.raises(SceneError, match=r"images\.txt:4: cannot parse"):
        convert("colmap", tmp_path / "q", tmp_path / "o", ConvertOptions(), log=lambda s: None)
