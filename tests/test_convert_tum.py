"""TUM RGB-D converter: association by nearest timestamp, quaternion order, depth factor, intrinsics choice."""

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
from videomvs.errors import SceneError

S = math.sqrt(0.5)
# depth frames; colour frames; ground truth (t, tx ty tz, qx qy qz qw)
DEPTH_T = [1.000, 1.033, 1.066, 1.100]
RGB_T = [1.005, 1.030, 1.070, 1.200]
GT = [
    (0.990, (1.0, 2.0, 3.0), (S, 0.0, 0.0, S)),  # 90 degrees about x
    (1.030, (0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 1.0)),  # identity
    (1.500, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0)),
]


def write_sequence(seq: Path, size=(640, 480)) -> None:
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    w, h = size
    rgb_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"]
    for k, t in enumerate(RGB_T):
        img = np.full((h, w, 3), (0, 0, 50 * k + 10), np.uint8)  # BGR: red = 50k + 10 marks the colour frame
        cv2.imwrite(str(seq / "rgb" / f"{t:.6f}.png"), img)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    depth_lines = ["# depth maps"]
    for k, t in enumerate(DEPTH_T):
        depth = np.full((h, w), 5000 * 1.234 + 5 * k, np.uint16)  # 1.234 m (+ k mm) at 5000 units per metre
        cv2.imwrite(str(seq / "depth" / f"{t:.6f}.png"), depth)
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
    gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for t, p, q in GT:
        gt_lines.append(f"{t:.4f} {p[0]} {p[1]} {p[2]} {q[0]} {q[1]} {q[2]} {q[3]}")
    (seq / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (seq / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (seq / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")


def test_association_poses_depth_and_intrinsics(tmp_path, capsys):
    seq = tmp_path / "rgbd_dataset_freiburg1_desk"
    write_sequence(seq)
    out = tmp_path / "out"
    convert("tum", seq, out, ConvertOptions(), log=print)
    printed = capsys.readouterr().out
    scene = load_scene(out / seq.name, require_depth=True)
    # depth 3 (t=1.100) has no colour frame within 0.02 s: dropped; names keep the depth index
    assert scene.names == ["000000.png", "000001.png", "000002.png"]
    # colour association: depth 1.000 -> rgb 1.005 (k=0), 1.033 -> 1.030 (k=1), 1.066 -> 1.070 (k=2)
    for i, k in enumerate([0, 1, 2]):
        assert tuple(read_image_rgb(scene.image_paths[i])[0, 0]) == (50 * k + 10, 0, 0)
        np.testing.assert_array_equal(read_depth_u16(scene.depth_paths[i]), 1234 + k)
    # pose association: 1.000 -> gt 0.990, 1.033 -> gt 1.030, 1.066 -> none within 0.02 s (NaN)
    R_x90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # quaternion (qx, qw) = (sqrt 1/2, sqrt 1/2)
    np.testing.assert_allclose(scene.world_T_cam[0][:3, :3], R_x90, atol=1e-12)
    np.testing.assert_allclose(scene.world_T_cam[0][:3, 3], (1, 2, 3))
    np.testing.assert_allclose(scene.world_T_cam[1], np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1], [0, 0, 0, 1]]))
    assert not scene.pose_valid(2)
    np.testing.assert_allclose(scene.K, [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    info = json.loads((out / seq.name / "conversion.json").read_text())
    assert "freiburg1" in info["intrinsics_source"] and "freiburg1" in printed
    assert info["association"]["dropped_without_color"] == 1 and info["association"]["without_pose"] == 1


def test_official_intrinsics_and_gap(tmp_path):
    seq = tmp_path / "rgbd_dataset_freiburg3_cabinet"
    write_sequence(seq)
    out = tmp_path / "out"
    convert("tum", tmp_path, out, ConvertOptions(tum_intrinsics="official", max_time_gap=0.2), log=lambda s: None)
    scene = load_scene(out / seq.name)
    np.testing.assert_array_equal(scene.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    # with a 0.2 s gap every depth frame finds a colour frame and a pose (1.100 -> rgb 1.070, gt 1.030)
    assert len(scene) == 4 and all(scene.pose_valid(i) for i in range(4))
    info = json.loads((out / seq.name / "conversion.json").read_text())
    assert "official" in info["intrinsics_source"]


def test_unknown_camera_falls_back(tmp_path):
    seq = tmp_path / "my_sequence"
    write_sequence(seq)
    convert("tum", seq, tmp_path / "out", ConvertOptions(), log=lambda s: None)
    info = json.loads((tmp_path / "out" / "my_sequence" / "conversion.json").read_text())
    assert "names no freiburg camera" in info["intrinsics_source"]


def test_malformed_groundtruth(tmp_path):
    seq = tmp_path / "rgbd_dataset_freiburg2_desk"
    write_sequence(seq)
    with open(seq / "groundtruth.txt", "a") as fh:
        fh.write("1.6 0 0 0 0 0 1\n")  # 7 numbers instead of 8
    with pytest.raises(SceneError, match=r"groundtruth\.txt:6: expected 8 numbers"):
        convert("tum", seq, tmp_path / "out", ConvertOptions(), log=lambda s: None)
