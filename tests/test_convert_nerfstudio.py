"""nerfstudio transforms.json converter: OpenGL -> OpenCV camera axes, per-frame intrinsics, depth files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16
from videomvs.errors import SceneError

W, H = 16, 12


def gl_pose(t) -> list:
    """OpenGL camera-to-world with identity rotation: the camera looks along world -z, its up is world +y."""
    T = np.eye(4)
    T[:3, 3] = t
    return T.tolist()


def write_capture(root: Path, frames_extra=None, top_extra=None, depth: bool = True) -> None:
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    frames = []
    for k, name in enumerate(["frame_00010.jpg", "frame_00002.jpg"]):
        cv2.imwrite(str(root / "images" / name), np.full((H, W, 3), 60 * k, np.uint8))
        fr = {"file_path": f"images/{name}", "transform_matrix": gl_pose((1.0 + k, 2.0, 3.0))}
        if depth:
            d = np.full((H // 4, W // 4), 2000 + k, np.uint16)  # quarter resolution, like phone depth
            cv2.imwrite(str(root / "depth" / f"{k}.png"), d)
            fr["depth_file_path"] = f"depth/{k}.png"
        fr.update((frames_extra or {}).get(k, {}))
        frames.append(fr)
    meta = {"camera_model": "OPENCV", "fl_x": 20.0, "fl_y": 22.0, "cx": 8.0, "cy": 6.0, "w": W, "h": H,
            "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    meta.update(top_extra or {})
    (root / "transforms.json").write_text(json.dumps(meta))


def test_axes_intrinsics_depth(tmp_path):
    write_capture(tmp_path / "cap")
    out = tmp_path / "scene"
    convert("nerfstudio", tmp_path / "cap", out, ConvertOptions(scale=0.5), log=lambda s: None)
    scene = load_scene(out, require_depth=True)
    info = json.loads((out / "conversion.json").read_text())
    # natural order: frame_00002 (second in the json) first
    assert info["source_files"] == [["000000", "images/frame_00002.jpg"], ["000001", "images/frame_00010.jpg"]]
    np.testing.assert_allclose(scene.K, [[20, 0, 7.5], [0, 22, 5.5], [0, 0, 1]])  # minus 0.5 px
    T = scene.world_T_cam[0]  # the json's frame 1: position (2, 2, 3), scaled by 0.5
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]))
    np.testing.assert_allclose(T[:3, 3], (1.0, 1.0, 1.5))
    # a world point 5 m in front of the camera (GL looks along -z) has OpenCV depth +5, and a point above the
    # camera (world +y) has a negative OpenCV y (image up)
    cam_T_world = np.linalg.inv(T)
    assert np.allclose(cam_T_world @ [1.0, 1.0, 1.5 - 5.0, 1.0], [0, 0, 5, 1])
    assert (cam_T_world @ [1.0, 2.0, -3.5, 1.0])[1] < 0
    d = read_depth_u16(scene.depth_paths[0])
    assert d.shape == (H, W) and (d == 2001).all()  # mm, upsampled to the image size


def test_per_frame_intrinsics(tmp_path):
    write_capture(tmp_path / "a", frames_extra={0: {"fl_x": 20.1}, 1: {"fl_x": 19.9}}, depth=False)
    lines: list[str] = []
    convert("nerfstudio", tmp_path / "a" / "transforms.json", tmp_path / "o", ConvertOptions(), log=lines.append)
    scene = load_scene(tmp_path / "o")
    assert scene.depth_paths is None
    np.testing.assert_allclose(scene.K[0, 0], 20.0)  # median of 20.1 and 19.9
    assert any("vary" in line for line in lines)
    write_capture(tmp_path / "b", frames_extra={0: {"fl_x": 25.0}}, depth=False)
    with pytest.raises(SceneError, match="intrinsics differ"):
        convert("nerfstudio", tmp_path / "b", tmp_path / "o2", ConvertOptions(), log=lambda s: None)


def test_malformed(tmp_path):
    write_capture(tmp_path / "c", frames_extra={1: {"transform_matrix": [[1, 0], [0, 1]]}})
    with pytest.raises(SceneError, match=r"transforms\.json: frames\[1\]: 'transform_matrix' must be"):
        convert("nerfstudio", tmp_path / "c", tmp_path / "o", ConvertOptions(), log=lambda s: None)
    write_capture(tmp_path / "d", top_extra={"camera_model": "OPENCV_FISHEYE"})
    with pytest.raises(SceneError, match="OPENCV_FISHEYE is not supported"):
        convert("nerfstudio", tmp_path / "d", tmp_path / "o", ConvertOptions(), log=lambda s: None)
    (tmp_path / "e").mkdir()
    (tmp_path / "e" / "transforms.json").write_text("{not json")
    with pytest.raises(SceneError, match="not valid JSON"):
        convert("nerfstudio", tmp_path / "e", tmp_path / "o", ConvertOptions(), log=lambda s: None)
