"""Scene reading and validation: valid scenes load, each malformed scene fails with a precise message."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest

from conftest import TINY_H, TINY_K, TINY_W, translation_poses, write_poses
from videomvs.data.scene import Scene, load_scene, read_depth_m, read_image_rgb, read_intrinsics, read_poses
from videomvs.errors import SceneError

VIDEOMVS = Path(sys.executable).with_name("videomvs")


# ---------------------------------------------------------------------------------------------------------------
# valid scenes


def test_tiny_scene_loads(scene_factory):
    root = scene_factory(n=4)
    scene = load_scene(root)
    assert isinstance(scene, Scene)
    assert len(scene) == 4
    assert scene.names == ["00000.png", "00001.png", "00002.png", "00003.png"]  # written in reverse order
    assert scene.image_paths == [root / "images" / n for n in scene.names]
    assert scene.depth_paths == [root / "depth" / n for n in scene.names]
    assert scene.image_size == (TINY_W, TINY_H)
    assert scene.K.dtype == np.float64 and np.array_equal(scene.K, TINY_K)
    assert scene.world_T_cam.shape == (4, 4, 4) and scene.world_T_cam.dtype == np.float64
    np.testing.assert_array_equal(scene.world_T_cam[3, :3, 3], [0.36, 0.0, 0.0])
    assert all(scene.pose_valid(i) for i in range(4))
    assert scene.index_of("00002.png") == 2
    with pytest.raises(SceneError, match="no image named"):
        scene.index_of("nope.png")


def test_read_image_rgb_channel_order_and_depth_metres(scene_factory):
    root = scene_factory(n=2)
    rgb = read_image_rgb(root / "images" / "00001.png")
    assert rgb.shape == (TINY_H, TINY_W, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 0]) == (255, 0, 0)  # written as pure red
    depth = read_depth_m(root / "depth" / "00001.png")
    assert depth.dtype == np.float32 and depth.shape == (TINY_H, TINY_W)
    assert depth[0, 0] == 0.0
    assert depth[3, 2] == np.float32(1120) / np.float32(1000)  # 1000 + 100·1 + 10·2 mm


def test_jpeg_images_and_no_depth(scene_factory):
    root = scene_factory(n=3, image_ext=".jpg", depth=False)
    scene = load_scene(root)
    assert scene.names == ["00000.jpg", "00001.jpg", "00002.jpg"]
    assert scene.depth_paths is None and not scene.has_depth
    with pytest.raises(SceneError, match="depth/ folder"):
        load_scene(root, require_depth=True)


def test_max_frames_takes_a_prefix(scene_factory):
    scene = load_scene(scene_factory(n=4), max_frames=2)
    assert scene.names == ["00000.png", "00001.png"]
    assert scene.world_T_cam.shape == (2, 4, 4) and len(scene.depth_paths) == 2
    with pytest.raises(ValueError):
        load_scene(scene_factory("other", n=2), max_frames=0)


def test_nan_and_inf_poses_mean_tracking_lost(scene_factory):
    poses = translation_poses(4)
    poses[1] = np.nan
    poses[2, 0, 3] = np.inf  # a single non-finite entry: no rigidity check, counts as lost
    root = scene_factory(poses=poses)
    scene = load_scene(root)
    assert [scene.pose_valid(i) for i in range(4)] == [True, False, False, True]
    text = (root / "poses.txt").read_text()
    assert "nan" in text and "inf" in text


def test_near_orthonormal_pose_and_blank_lines_are_accepted(tmp_path):
    pose = np.eye(4)
    pose[:3, :3] += 2e-5  # HoloLens-like: orthonormal to ~1e-5 only
    path = tmp_path / "poses.txt"
    write_poses(path, pose[None])
    path.write_text("\n" + path.read_text() + "\n\n")
    poses = read_poses(path)
    assert poses.shape == (1, 4, 4)
    np.testing.assert_array_equal(poses[0], pose)


def test_check_files_false_defers_decoding(scene_factory):
    root = scene_factory(n=4)
    p = root / "images" / "00002.png"
    p.write_bytes(p.read_bytes()[:40])
    scene = load_scene(root, check_files=False)  # only the first image is decoded
    assert len(scene) == 4
    with pytest.raises(SceneError, match="00002.png"):
        scene.image(2)


def test_hololens_scene(hololens_dir):
    scene = load_scene(hololens_dir)
    assert len(scene) == 373
    assert scene.names[0] == "00003.png" and scene.names[-1] == "00378.png"
    assert "00237.png" not in scene.names  # the names have gaps
    assert scene.image_size == (540, 360)
    np.testing.assert_allclose(scene.K[[0, 1, 0, 1], [0, 1, 2, 2]], [495.5678, 495.4820, 269.5029, 169.1941], atol=1e-4)
    assert all(scene.pose_valid(i) for i in range(len(scene)))
    assert [p.name for p in scene.depth_paths] == scene.names
    depth = scene.depth(0)
    assert depth.shape == (360, 540) and 6.0 < depth.max() < 7.0


def test_trailing_bytes_after_the_end_marker_are_accepted(tmp_path):
    rgb = np.zeros((TINY_H, TINY_W, 3), np.uint8)
    rgb[..., 1] = 200
    for ext in (".png", ".jpg"):
        path = tmp_path / f"x{ext}"
        path.write_bytes(_encode(rgb[..., ::-1], ext) + b"\x00trailer" * 20)  # e.g. a phone's JPEG trailer
        assert read_image_rgb(path)[5, 5, 1] > 190


def test_intrinsics_single_line_is_accepted(tmp_path):
    path = tmp_path / "K.txt"
    path.write_text("10 0 4 0 11 3 0 0 1\n")
    np.testing.assert_array_equal(read_intrinsics(path, (8, 6)), [[10, 0, 4], [0, 11, 3], [0, 0, 1]])


# ---------------------------------------------------------------------------------------------------------------
# malformed scenes: one defect each


def _encode(image: np.ndarray, ext: str = ".png") -> bytes:
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _set_pose_line(root: Path, line_no: int, text: str) -> None:
    lines = (root / "poses.txt").read_text().splitlines()
    lines[line_no - 1] = text
    (root / "poses.txt").write_text("\n".join(lines) + "\n")


def _set_pose(root: Path, line_no: int, pose: np.ndarray) -> None:
    _set_pose_line(root, line_no, " ".join(f"{v:.18e}" for v in pose.reshape(-1)))


def _rotation_scaled(s: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] *= s
    return pose


def _write_K(root: Path, text: str) -> None:
    (root / "K.txt").write_text(text)


def _truncated_jpeg(root: Path) -> None:
    (root / "images" / "00001.png").unlink()
    noise = np.random.default_rng(1).integers(0, 256, size=(TINY_H, TINY_W, 3), dtype=np.uint8)
    data = _encode(noise, ".jpg")  # noise: the entropy-coded scan is long enough to cut into
    (root / "images" / "00001.jpg").write_bytes(data[: len(data) - 40])


def _noise_jpeg() -> bytes:
    noise = np.random.default_rng(1).integers(0, 256, size=(TINY_H, TINY_W, 3), dtype=np.uint8)
    return _encode(noise, ".jpg")  # noise: the entropy-coded scan is long enough to damage


def _jpeg_with_garbage_inside(root: Path) -> None:
    """Bytes inserted in the middle of the scan: the file still ends with its end-of-image marker."""
    (root / "images" / "00001.png").unlink()
    data = _noise_jpeg()
    middle = (data.rfind(b"\xff\xda") + len(data)) // 2
    garbage = np.random.default_rng(2).integers(0, 255, 48, dtype=np.uint8).tobytes().replace(b"\xff", b"\x00")
    (root / "images" / "00001.jpg").write_bytes(data[:middle] + garbage + data[middle:])


def _jpeg_cut_and_closed(root: Path) -> None:
    """A truncated JPEG with an end-of-image marker appended (what some broken writers leave behind)."""
    (root / "images" / "00001.png").unlink()
    data = _noise_jpeg()
    (root / "images" / "00001.jpg").write_bytes(data[: len(data) - 40] + b"\xff\xd9")


def _rename_image(root: Path, old: str, new: str) -> None:
    (root / "images" / old).rename(root / "images" / new)
    (root / "depth" / (Path(old).stem + ".png")).rename(root / "depth" / (Path(new).stem + ".png"))


MALFORMED: dict[str, tuple[Callable[[Path], None], tuple[str, ...]]] = {
    "scene_missing": (lambda r: shutil.rmtree(r), ("scene folder does not exist",)),
    "images_dir_missing": (lambda r: shutil.rmtree(r / "images"), ("images", "missing images/ folder")),
    "no_images": (lambda r: [p.unlink() for p in (r / "images").iterdir()], ("images", "no images")),
    "poses_missing": (lambda r: (r / "poses.txt").unlink(), ("poses.txt", "missing")),
    "K_missing": (lambda r: (r / "K.txt").unlink(), ("K.txt", "missing")),
    "pose_count_mismatch": (
        lambda r: (r / "poses.txt").write_text((r / "poses.txt").read_text() + "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n"),
        ("poses.txt", "5 poses", "4 images"),
    ),
    "image_truncated": (lambda r: _truncate(r / "images" / "00002.png"), ("images/00002.png", "truncated PNG")),
    "image_not_an_image": (
        lambda r: (r / "images" / "00001.png").write_bytes(b"this is not a PNG file"),
        ("images/00001.png", "not a readable image"),
    ),
    "image_jpeg_truncated": (_truncated_jpeg, ("images/00001.jpg", "truncated JPEG")),
    "image_jpeg_garbage_inside": (_jpeg_with_garbage_inside, ("images/00001.jpg", "corrupt JPEG", "extraneous bytes")),
    "image_jpeg_cut_and_closed": (_jpeg_cut_and_closed, ("images/00001.jpg", "corrupt JPEG", "premature end")),
    "image_name_with_space": (
        lambda r: _rename_image(r, "00002.png", "00002 copy.png"),
        ("images", "'00002 copy.png'", "whitespace"),
    ),
    "image_name_with_newline": (
        lambda r: _rename_image(r, "00001.png", "0000\n1.png"),
        ("images", "'0000\\n1.png'", "whitespace"),
    ),
    "image_name_with_tab": (lambda r: _rename_image(r, "00003.png", "0000\t3.png"), ("images", "whitespace")),
    "image_name_with_trailing_newline": (
        lambda r: (r / "images" / "00003.png").rename(r / "images" / "00003.png\n"),
        ("images", "'00003.png\\n'", "whitespace"),
    ),
    "image_size_differs": (
        lambda r: (r / "images" / "00003.png").write_bytes(_encode(np.zeros((10, TINY_W, 3), np.uint8))),
        ("images/00003.png", "16×10", "one size"),
    ),
    "duplicate_image_stem": (
        lambda r: (r / "images" / "00001.jpg").write_bytes(_encode(np.zeros((TINY_H, TINY_W, 3), np.uint8), ".jpg")),
        ("images", "00001.jpg", "00001.png"),
    ),
    "depth_not_uint16": (
        lambda r: (r / "depth" / "00001.png").write_bytes(_encode(np.full((TINY_H, TINY_W), 7, np.uint8))),
        ("depth/00001.png", "uint16", "uint8"),
    ),
    "depth_size_differs": (
        lambda r: (r / "depth" / "00002.png").write_bytes(_encode(np.full((6, 8), 1000, np.uint16))),
        ("depth/00002.png", "8×6"),
    ),
    "depth_missing_for_an_image": (lambda r: (r / "depth" / "00003.png").unlink(), ("depth", "00003.png")),
    "depth_truncated": (lambda r: _truncate(r / "depth" / "00000.png"), ("depth/00000.png", "truncated PNG")),
    "K_not_3x3": (lambda r: _write_K(r, "20 0 7.5\n0 21 5.5\n"), ("K.txt", "3×3")),
    "K_not_finite": (lambda r: _write_K(r, "nan 0 7.5\n0 21 5.5\n0 0 1\n"), ("K.txt", "NaN")),
    "K_not_numbers": (lambda r: _write_K(r, "fx 0 7.5\n0 21 5.5\n0 0 1\n"), ("K.txt", "non-numeric")),
    "K_negative_focal": (lambda r: _write_K(r, "-20 0 7.5\n0 21 5.5\n0 0 1\n"), ("K.txt", "focal lengths must be positive")),
    "K_principal_point_outside": (lambda r: _write_K(r, "20 0 40\n0 21 5.5\n0 0 1\n"), ("K.txt", "principal point", "16×12")),
    "pose_not_a_number": (
        lambda r: _set_pose_line(r, 3, " ".join(["1", "0", "0", "abc"] + ["0"] * 12)),
        ("poses.txt line 3", "'abc'"),
    ),
    "pose_wrong_count": (lambda r: _set_pose_line(r, 2, " ".join(["1"] * 12)), ("poses.txt line 2", "16 numbers", "found 12")),
    "pose_bad_last_row": (
        lambda r: _set_pose_line(r, 4, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1"),
        ("poses.txt line 4", "last row", "0 0 0 1"),
    ),
    "pose_not_orthonormal": (lambda r: _set_pose(r, 2, _rotation_scaled(1.01)), ("poses.txt line 2", "orthonormal")),
    "pose_reflection": (
        lambda r: _set_pose(r, 3, np.diag([1.0, 1.0, -1.0, 1.0])),
        ("poses.txt line 3", "determinant", "reflection"),
    ),
}


@pytest.mark.parametrize("defect", sorted(MALFORMED))
def test_malformed_scene_raises_scene_error(scene_factory, defect):
    mutate, expected = MALFORMED[defect]
    root = scene_factory(n=4)
    mutate(root)
    with pytest.raises(SceneError) as info:
        load_scene(root)
    message = str(info.value)
    for part in expected:
        assert part in message, f"{defect}: {part!r} not in {message!r}"


@pytest.mark.parametrize("defect", sorted(MALFORMED))
def test_malformed_scene_cli_fails_cleanly(scene_factory, tmp_path, defect):
    mutate, expected = MALFORMED[defect]
    root = scene_factory(n=4)
    mutate(root)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "index.txt"
    proc = subprocess.run(
        [str(VIDEOMVS), "keyframes", str(root), "--measurement-frames", "2", "--out", str(out), "--check-images"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert expected[0] in proc.stderr
    assert "Corrupt JPEG data" not in proc.stderr.replace("libjpeg: Corrupt JPEG data", "")  # no raw libjpeg line
    assert not out.exists()
    assert list(out_dir.iterdir()) == []  # no temporary files left behind


def test_cli_on_valid_tiny_scene_writes_the_index(scene_factory, tmp_path):
    root = scene_factory(n=4)
    out = tmp_path / "index.txt"
    proc = subprocess.run(
        [str(VIDEOMVS), "keyframes", str(root), "--measurement-frames", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    # 0.12 m per frame: every frame after the first is a keyframe; the best baseline is the nearest to 0.15 m
    assert out.read_text() == "00001.png 00000.png\n00002.png 00001.png 00000.png\n00003.png 00002.png 00001.png\n"


def test_keyframes_decodes_every_image_only_with_check_images(scene_factory, tmp_path):
    """The index needs only the poses and names: a damaged later image is found only with --check-images."""
    root = scene_factory(n=4)
    _truncate(root / "images" / "00002.png")
    out = tmp_path / "index.txt"
    command = [str(VIDEOMVS), "keyframes", str(root), "--out", str(out)]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert out.read_text().startswith("00001.png 00000.png\n")
    out.unlink()
    proc = subprocess.run(command + ["--check-images"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "images/00002.png" in proc.stderr and "truncated PNG" in proc.stderr
    assert not out.exists()


def test_a_valid_jpeg_is_read_and_libjpeg_stays_quiet(tmp_path, capfd):
    path = tmp_path / "x.jpg"
    path.write_bytes(_noise_jpeg())
    assert read_image_rgb(path).shape == (TINY_H, TINY_W, 3)
    captured = capfd.readouterr()
    assert captured.err == "" and captured.out == ""


def test_corrupt_jpeg_is_refused_when_read_later_too(scene_factory):
    """With check_files=False the corrupt JPEG is found when its frame is read (no silent garbled image)."""
    root = scene_factory(n=4)
    _jpeg_with_garbage_inside(root)
    scene = load_scene(root, check_files=False)
    assert scene.image(0).shape == (TINY_H, TINY_W, 3)
    with pytest.raises(SceneError, match=r"00001\.jpg: corrupt JPEG"):
        scene.image(1)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("progress", [True, False])
def test_file_checks_show_progress_on_a_terminal_unless_disabled(scene_factory, monkeypatch, progress):
    root = scene_factory(n=4)
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    load_scene(root, progress=progress)
    assert ("checking scene files" in terminal.getvalue()) is progress
