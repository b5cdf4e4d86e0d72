"""RGB-D Scenes v2 converter: quaternion w first, depth in 1/10000 m."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16
from videomvs.errors import SceneError

S = math.sqrt(0.5)


def write_root(root: Path, size=(640, 480)) -> None:
    img_dir = root / "imgs" / "scene_01"
    img_dir.mkdir(parents=True)
    (root / "pc").mkdir()
    w, h = size
    for k in range(2):
        cv2.imwrite(str(img_dir / f"{k:05d}-color.png"), np.full((h, w, 3), 30 * k, np.uint8))
        depth = np.full((h, w), 12340, np.uint16)  # 1.234 m in 1/10000 m
        depth[0, 0] = 12346  # 1.2346 m -> 1235 mm (rounded)
        depth[0, 1] = 0
        cv2.imwrite(str(img_dir / f"{k:05d}-depth.png"), depth)
    # qw qx qy qz tx ty tz: 90 degrees about z, then the identity
    (root / "pc" / "01.pose").write_text(f"{S} 0 0 {S} 0.5 -1 2\n1 0 0 0 0 0 0\n")


def test_convert(tmp_path):
    write_root(tmp_path / "rgbd-scenes-v2")
    out = tmp_path / "out"
    convert("rgbdscenes", tmp_path / "rgbd-scenes-v2", out, ConvertOptions(), log=lambda s: None)
    scene = load_scene(out / "scene_01", require_depth=True)
    R_z90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], float)
    np.testing.assert_allclose(scene.world_T_cam[0][:3, :3], R_z90, atol=1e-12)
    np.testing.assert_allclose(scene.world_T_cam[0][:3, 3], (0.5, -1, 2))
    np.testing.assert_allclose(scene.world_T_cam[1], np.eye(4))
    d = read_depth_u16(scene.depth_paths[0])
    assert (d[0, 0], d[0, 1], d[5, 5]) == (1235, 0, 1234)
    np.testing.assert_allclose(scene.K, [[570.3, 0, 320], [0, 570.3, 240], [0, 0, 1]])


def test_too_few_poses(tmp_path):
    write_root(tmp_path, size=(64, 48))
    (tmp_path / "pc" / "01.pose").write_text(f"{S} 0 0 {S} 0.5 -1 2\n")
    with pytest.raises(SceneError, match=r"01\.pose: 1 poses for 2 colour images"):
        convert("rgbdscenes", tmp_path, tmp_path / "out", ConvertOptions(intrinsics=(57, 57, 32, 24)), log=lambda s: None)
    (tmp_path / "pc" / "01.pose").write_text("0 0 0 0 0 0 0\n1 0 0 0 0 0 0\n")
    with pytest.raises(SceneError, match=r"01\.pose:1: quaternion .* is zero"):
        convert("rgbdscenes", tmp_path, tmp_path / "out", ConvertOptions(intrinsics=(57, 57, 32, 24)), log=lambda s: None)
