"""7-Scenes converter on a tiny dataset written in the 7-Scenes layout."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16, read_image_rgb
from videomvs.errors import ConfigError, SceneError

W, H = 640, 480


def pose_of(k: int) -> np.ndarray:
    a = np.deg2rad(10.0 * k)  # rotation about y by 10k degrees, camera moving along x
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = (0.1 * k, 0.2, -0.3)
    return T


def write_seq(seq: Path, n: int = 3, size: tuple[int, int] = (W, H)) -> None:
    seq.mkdir(parents=True)
    w, h = size
    for k in range(n):
        color = np.zeros((h, w, 3), np.uint8)
        color[..., 0] = 10 * k + 5  # red channel marks the frame
        color[: h // 2, :, 2] = 200  # blue top half: checks RGB order
        cv2.imwrite(str(seq / f"frame-{k:06d}.color.png"), color[..., ::-1])
        depth = np.full((h, w), 1500 + k, np.uint16)
        depth[0, 0] = 65535  # invalid
        cv2.imwrite(str(seq / f"frame-{k:06d}.depth.png"), depth)
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", pose_of(k), fmt="%.9e")


def test_root_with_two_scenes(tmp_path):
    root = tmp_path / "7scenes"
    write_seq(root / "chess" / "seq-01", 3)
    write_seq(root / "fire" / "seq-02", 2)
    (root / "chess" / "seq-01.zip").write_bytes(b"")  # archives beside the folders are ignored
    out = tmp_path / "out"
    lines: list[str] = []
    res = convert("7scenes", root, out, ConvertOptions(), log=lines.append)
    assert [r.name for r in res] == ["chess-seq-01", "fire-seq-02"]
    scene = load_scene(out / "chess-seq-01", require_depth=True)
    assert scene.names == ["000000.png", "000001.png", "000002.png"]
    np.testing.assert_array_equal(scene.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    np.testing.assert_allclose(scene.world_T_cam, np.stack([pose_of(k) for k in range(3)]), atol=1e-9)
    d = read_depth_u16(scene.depth_paths[1])
    assert d[0, 0] == 0 and d[0, 1] == 1501 and d[-1, -1] == 1501  # 65535 -> 0, others in mm unchanged
    img = read_image_rgb(scene.image_paths[2])
    assert tuple(img[0, 0]) == (25, 0, 200) and tuple(img[-1, 0]) == (25, 0, 0)
    assert any("not registered" in line for line in lines)  # raw depth warning printed


def test_rendered_depth_and_intrinsics(tmp_path):
    seq = tmp_path / "heads" / "seq-02"
    write_seq(seq, 2, size=(64, 48))
    rendered = tmp_path / "rendered" / "7scenes_heads" / "train" / "depth"
    rendered.mkdir(parents=True)
    for k in range(2):
        cv2.imwrite(str(rendered / f"seq02_frame-{k:06d}.depth.png"), np.full((48, 64), 2000 + k, np.uint16))
    # a map of another sequence must not be picked
    cv2.imwrite(str(rendered / "seq01_frame-000000.depth.png"), np.full((48, 64), 7, np.uint16))
    out = tmp_path / "out"
    opts = ConvertOptions(rendered_depth=tmp_path / "rendered", intrinsics=(52.5, 52.5, 32.0, 24.0), size=(32, 24))
    convert("7scenes", seq, out, opts, log=lambda s: None)
    scene = load_scene(out / "heads-seq-02", require_depth=True)
    np.testing.assert_allclose(scene.K, [[26.25, 0, 16], [0, 26.25, 12], [0, 0, 1]])
    assert scene.image_size == (32, 24)
    assert (read_depth_u16(scene.depth_paths[1]) == 2001).all()
    info = json.loads((out / "heads-seq-02" / "conversion.json").read_text())
    assert "rendered" in info["depth_source"] and "--intrinsics" in info["intrinsics_source"]


def test_wrong_size_without_intrinsics(tmp_path):
    seq = tmp_path / "chess" / "seq-03"
    write_seq(seq, 1, size=(64, 48))
    with pytest.raises(SceneError, match="64x48.*640x480"):
        convert("7scenes", seq, tmp_path / "out", ConvertOptions(), log=lambda s: None)


def test_bad_pose_file_and_validation(tmp_path):
    seq = tmp_path / "office" / "seq-01"
    write_seq(seq, 2)
    (seq / "frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n")
    out = tmp_path / "out"
    with pytest.raises(SceneError, match=r"frame-000001\.pose\.txt:3: expected 4 numbers"):
        convert("7scenes", seq, out, ConvertOptions(), log=lambda s: None)
    assert list(out.iterdir()) == []  # the partial folder was removed
    # a parseable but non-rigid pose is caught by the validation pass (load_scene) before the rename
    np.savetxt(seq / "frame-000001.pose.txt", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(SceneError, match="failed validation.*orthonormal"):
        convert("7scenes", seq, out, ConvertOptions(), log=lambda s: None)
    assert list(out.iterdir()) == []


def test_missing_rendered_depth_and_unused_option(tmp_path):
    seq = tmp_path / "stairs" / "seq-06"
    write_seq(seq, 1, size=(64, 48))
    (tmp_path / "r").mkdir()
    cv2.imwrite(str(tmp_path / "r" / "seq06_frame-000005.depth.png"), np.zeros((48, 64), np.uint16))
    opts = ConvertOptions(rendered_depth=tmp_path / "r", intrinsics=(50, 50, 32, 24))
    with pytest.raises(SceneError, match="no rendered depth map for stairs seq-06 frame 0"):
        convert("7scenes", seq, tmp_path / "out", opts, log=lambda s: None)
    with pytest.raises(ConfigError, match="--max-time-gap"):
        convert("7scenes", seq, tmp_path / "out", ConvertOptions(max_time_gap=0.5), log=lambda s: None)
