"""Shared converter machinery: sizes, K scaling, quaternions, resumability, overwrite, the CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.convert import convert
from videomvs.convert.common import (
    ConvertOptions,
    Frame,
    SceneWriter,
    parse_size,
    partial_dir_for,
    resize_color,
    rotation_from_quaternion,
    scale_K,
)
from videomvs.data.scene import load_scene
from videomvs.errors import ConfigError, SceneError

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "videomvs.cli"]


def write_7scenes_seq(seq: Path, n: int = 2, w: int = 32, h: int = 24) -> None:
    seq.mkdir(parents=True)
    for k in range(n):
        cv2.imwrite(str(seq / f"frame-{k:06d}.color.png"), np.full((h, w, 3), 10 * k, np.uint8))
        cv2.imwrite(str(seq / f"frame-{k:06d}.depth.png"), np.full((h, w), 1000 + k, np.uint16))
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        np.savetxt(seq / f"frame-{k:06d}.pose.txt", T)


OPTS = dict(intrinsics=(30.0, 30.0, 16.0, 12.0))


def test_parse_size():
    assert parse_size("640x480") == (640, 480)
    assert parse_size(" 32X24 ") == (32, 24)
    for bad in ("640", "640x", "x480", "640*480", "0x10", "-1x5"):
        with pytest.raises(ConfigError, match="--size"):
            parse_size(bad)


def test_scale_K_and_resize():
    K = np.array([[500.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    np.testing.assert_allclose(scale_K(K, (640, 480), (320, 120)), [[250, 0, 160], [0, 100, 60], [0, 0, 1]])
    img = np.zeros((4, 4, 3), np.uint8)
    img[:2, :2] = 200  # area shrink averages 2x2 blocks exactly
    np.testing.assert_array_equal(resize_color(img, (2, 2))[..., 0], [[200, 0], [0, 0]])
    assert resize_color(img, (8, 6)).shape == (6, 8, 3)


def test_quaternion_matches_axis_angle():
    # 120 degrees about (1, 1, 1)/sqrt 3 permutes the axes: x -> y -> z -> x
    half = math.radians(60)
    s = math.sin(half) / math.sqrt(3)
    R = rotation_from_quaternion(math.cos(half), s, s, s)
    np.testing.assert_allclose(R, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(rotation_from_quaternion(2.0, 0, 0, 0), np.eye(3))  # normalised
    with pytest.raises(SceneError, match="here: quaternion"):
        rotation_from_quaternion(0, 0, 0, 0, where="here")


def test_resize_option_scales_K(tmp_path):
    write_7scenes_seq(tmp_path / "chess" / "seq-01")
    convert("7scenes", tmp_path / "chess", tmp_path / "out", ConvertOptions(size=(16, 6), **OPTS), log=lambda s: None)
    scene = load_scene(tmp_path / "out" / "chess-seq-01", require_depth=True)
    assert scene.image_size == (16, 6)
    np.testing.assert_allclose(scene.K, [[15, 0, 8], [0, 7.5, 3], [0, 0, 1]])  # x 16/32, y 6/24


def test_resume_overwrite_and_foreign_folder(tmp_path):
    write_7scenes_seq(tmp_path / "fire" / "seq-01")
    write_7scenes_seq(tmp_path / "fire" / "seq-02")
    out = tmp_path / "out"
    opts = ConvertOptions(**OPTS)
    # an interrupted earlier run left a partial folder: it is discarded and the scene converted again
    stale = partial_dir_for(out / "fire-seq-01")
    (stale / "images").mkdir(parents=True)
    (stale / "images" / "junk.png").write_bytes(b"x")
    res = convert("7scenes", tmp_path / "fire", out, opts, log=lambda s: None)
    assert [r.status for r in res] == ["converted", "converted"] and not stale.exists()
    assert sorted(os.listdir(out)) == ["fire-seq-01", "fire-seq-02"]
    # the second run skips complete scenes
    (out / "fire-seq-02" / "marker").write_text("kept")
    res = convert("7scenes", tmp_path / "fire", out, opts, log=lambda s: None)
    assert [r.status for r in res] == ["skipped", "skipped"] and (out / "fire-seq-02" / "marker").exists()
    # --overwrite converts again and replaces the folder
    res = convert("7scenes", tmp_path / "fire", out, ConvertOptions(overwrite=True, frame_skip=2, **OPTS),
                  log=lambda s: None)
    assert [r.status for r in res] == ["converted", "converted"]
    assert not (out / "fire-seq-02" / "marker").exists()
    assert json.loads((out / "fire-seq-02" / "conversion.json").read_text())["settings"]["frame_skip"] == 2
    assert sorted(os.listdir(out)) == ["fire-seq-01", "fire-seq-02"]
    # a folder not written by the converter is never replaced, even with --overwrite
    (out / "fire-seq-01" / "conversion.json").unlink()
    for overwrite in (False, True):
        with pytest.raises(ConfigError, match="not written by 'videomvs convert'"):
            convert("7scenes", tmp_path / "fire", out, ConvertOptions(overwrite=overwrite, **OPTS), log=lambda s: None)


def test_error_mid_scene_leaves_nothing(tmp_path):
    seq = tmp_path / "pumpkin" / "seq-03"
    write_7scenes_seq(seq, n=3)
    (seq / "frame-000002.depth.png").write_bytes(b"not a png")
    out = tmp_path / "out"
    with pytest.raises(SceneError, match=r"frame-000002\.depth\.png: not a readable"):
        convert("7scenes", seq, out, ConvertOptions(**OPTS), log=lambda s: None)
    assert list(out.iterdir()) == []


def test_writer_checks_frames(tmp_path):
    w = SceneWriter(tmp_path / "s", np.eye(3) * 10 + np.diag([0, 0, -9]), (8, 6), None, has_depth=True)
    good = np.zeros((6, 8, 3), np.uint8)
    with pytest.raises(SceneError, match="image is 4x6, expected 8x6"):
        w.add(Frame("000000", np.zeros((6, 4, 3), np.uint8), np.zeros((6, 4), np.uint16), np.eye(4)))
    with pytest.raises(SceneError, match="depth must be uint16"):
        w.add(Frame("000000", good, np.zeros((6, 8), np.float32), np.eye(4)))
    w.abort()
    assert not partial_dir_for(tmp_path / "s").exists()


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    return subprocess.run([*CLI, "convert", *args], capture_output=True, text=True, env=env, timeout=120)


def test_cli_success_and_errors(tmp_path):
    write_7scenes_seq(tmp_path / "heads" / "seq-01")
    out = tmp_path / "out"
    proc = _run_cli("7scenes", str(tmp_path / "heads"), "--out", str(out), "--intrinsics", "30", "30", "16", "12",
                    "--size", "16x12")
    assert proc.returncode == 0, proc.stderr
    assert "intrinsics: --intrinsics 30 30 16 12" in proc.stdout and "1 scene(s) converted" in proc.stdout
    assert load_scene(out / "heads-seq-01").image_size == (16, 12)
    proc = _run_cli("7scenes", str(tmp_path / "heads"), "--out", str(out), "--intrinsics", "30", "30", "16", "12",
                    "--size", "16x12")
    assert proc.returncode == 0 and "already converted" in proc.stdout
    for args, message in [
        (["7scenes", str(tmp_path / "nowhere"), "--out", str(out)], "no such folder"),
        (["7scenes", str(tmp_path / "heads"), "--out", str(out), "--size", "16by12"], "--size must look like"),
        (["tum", str(tmp_path / "heads"), "--out", str(out)], "no TUM sequence"),
        (["scannet", str(tmp_path / "heads"), "--out", str(out)], "no .sens files"),
    ]:
        proc = _run_cli(*args)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert message in proc.stderr and "Traceback" not in proc.stderr


def test_convert_command_nests_the_library_options():
    """One definition: the command's options are ConvertOptions (types and defaults included), not a copy."""
    import dataclasses

    from videomvs.cli import parse_config
    from videomvs.commands.convert import ConvertConfig
    from videomvs.convert.common import ConvertOptions

    assert [f.name for f in dataclasses.fields(ConvertConfig)] == ["format", "src", "out", "conversion", "check"]
    cfg = parse_config("convert", ConvertConfig, ["tum", "src", "--out", "o", "--size", "640x480",
                                                  "--frame-skip", "3", "--tum-intrinsics", "official"], "convert")
    assert isinstance(cfg.conversion, ConvertOptions)
    assert cfg.conversion == ConvertOptions(frame_skip=3, size=(640, 480), tum_intrinsics="official")
    assert parse_config("convert", ConvertConfig, ["tum", "src", "--out", "o"], "convert").conversion == \
        ConvertOptions()


def test_convert_bad_size_is_exit_2(tmp_path):
    proc = _run_cli("tum", str(tmp_path), "--out", str(tmp_path / "o"), "--size", "640by480")
    assert proc.returncode == 2 and "WIDTHxHEIGHT" in proc.stderr and "Traceback" not in proc.stderr
