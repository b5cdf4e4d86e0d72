"""Augmented ICL-NUIM converter: .log trajectory, jpg colour, depth-clean PNG."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16, read_image_rgb
from videomvs.errors import SceneError

POSES = [
    np.array([[0, -1, 0, 1.5], [1, 0, 0, -0.25], [0, 0, 1, 2.0], [0, 0, 0, 1]], float),  # 90 deg about z
    np.array([[1, 0, 0, 0.0], [0, 1, 0, 0.0], [0, 0, 1, 0.0], [0, 0, 0, 1]], float),
]


def write_icl(root: Path, seq: str = "livingroom1", size=(64, 48)) -> None:
    (root / f"{seq}-color").mkdir(parents=True)
    (root / f"{seq}-depth-clean").mkdir()
    w, h = size
    lines = []
    for k, T in enumerate(POSES):
        cv2.imwrite(str(root / f"{seq}-color" / f"{k:05d}.jpg"), np.full((h, w, 3), (200, 100, 20), np.uint8))
        cv2.imwrite(str(root / f"{seq}-depth-clean" / f"{k:05d}.png"), np.full((h, w), 2500 + k, np.uint16))
        lines.append(f"{k} {k} {k + 1}")
        lines += [" ".join(f"{v:.8f}" for v in row) for row in T]
    (root / f"{seq}-traj.txt").write_text("\n".join(lines) + "\n")


def test_convert(tmp_path):
    write_icl(tmp_path / "icl", "livingroom1")
    write_icl(tmp_path / "icl", "office2")
    out = tmp_path / "out"
    res = convert("iclnuim", tmp_path / "icl", out, ConvertOptions(intrinsics=(52.5, 52.5, 32.0, 24.0)),
                  log=lambda s: None)
    assert [r.name for r in res] == ["livingroom1", "office2"]
    scene = load_scene(out / "livingroom1", require_depth=True)
    np.testing.assert_allclose(scene.world_T_cam, np.stack(POSES))
    np.testing.assert_array_equal(read_depth_u16(scene.depth_paths[1]), 2501)  # mm, unchanged
    rgb = read_image_rgb(scene.image_paths[0])[10, 10].astype(int)
    assert np.abs(rgb - (20, 100, 200)).max() <= 3  # jpg, BGR on disk -> RGB
    np.testing.assert_allclose(scene.K, [[52.5, 0, 32], [0, 52.5, 24], [0, 0, 1]])


def test_default_intrinsics_need_640x480(tmp_path):
    write_icl(tmp_path, "office1", size=(640, 480))
    convert("iclnuim", tmp_path / "office1-traj.txt", tmp_path / "out", ConvertOptions(), log=lambda s: None)
    scene = load_scene(tmp_path / "out" / "office1")
    np.testing.assert_array_equal(scene.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])


def test_malformed_trajectory(tmp_path):
    write_icl(tmp_path, "livingroom2")
    traj = tmp_path / "livingroom2-traj.txt"
    lines = traj.read_text().splitlines()
    lines[2] = "0 1 0 0 7"  # five numbers in a matrix row
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneError, match=r"livingroom2-traj\.txt:3: expected 4 numbers"):
        convert("iclnuim", tmp_path, tmp_path / "out", ConvertOptions(intrinsics=(50, 50, 32, 24)), log=lambda s: None)
    # fewer images than poses
    write_icl(tmp_path / "b", "office1")
    (tmp_path / "b" / "office1-color" / "00001.jpg").unlink()
    with pytest.raises(SceneError, match="2 poses but 1 colour"):
        convert("iclnuim", tmp_path / "b", tmp_path / "out", ConvertOptions(intrinsics=(50, 50, 32, 24)), log=lambda s: None)
