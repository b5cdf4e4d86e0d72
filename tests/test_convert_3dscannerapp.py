"""3D Scanner App "All Data" exports: round trip from a synthetic scene, confidence, thinning, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _captures import DEPTH_DOWN, assert_consistent, assert_round_trip, cli_error, render_capture, write_3dscannerapp

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16


@pytest.fixture(scope="module")
def cap():
    return render_capture(8)


def test_round_trip_and_axes(tmp_path, cap):
    src = write_3dscannerapp(tmp_path / "scan", cap, no_image=(3,))
    lines: list[str] = []
    convert("3dscannerapp", src, tmp_path / "out", log=lines.append)
    scene = load_scene(tmp_path / "out", require_depth=True)
    assert_round_trip(scene, cap, [0, 1, 2, 4, 5, 6, 7])
    assert any("1 frame(s) have no JPEG and are skipped" in line for line in lines)
    assert json.loads((tmp_path / "out" / "conversion.json").read_text())["scene"] == "synthetic-scan"
    assert_consistent(scene)


def test_confidence_and_max_fps(tmp_path, cap):
    src = write_3dscannerapp(tmp_path / "scan", cap)
    convert("3dscannerapp", src, tmp_path / "all", ConvertOptions(min_confidence=0), log=lambda s: None)
    kept = read_depth_u16(load_scene(tmp_path / "all").depth_paths[0])
    assert (kept[: 4 * DEPTH_DOWN, : 4 * DEPTH_DOWN] > 0).all()  # the low-confidence block is kept with 0
    convert("3dscannerapp", src, tmp_path / "thin", ConvertOptions(max_fps=5), log=lambda s: None)
    assert load_scene(tmp_path / "thin").names == [f"{i:06d}.png" for i in (0, 2, 4, 6)]  # 10 fps -> 5 fps


def test_bad_inputs(tmp_path, cap, capsys):
    src = write_3dscannerapp(tmp_path / "scan", cap)
    (src / "frame_00002.json").write_text('{"cameraPoseARFrame": [1, 0, 0')
    line = cli_error(capsys, ["convert", "3dscannerapp", str(src), "--out", str(tmp_path / "o")])
    assert "frame_00002.json: not valid JSON" in line and not (tmp_path / "o").exists()
    src = write_3dscannerapp(tmp_path / "scan2", cap)
    jpg = src / "frame_00004.jpg"
    jpg.write_bytes(jpg.read_bytes()[: len(jpg.read_bytes()) // 2])
    line = cli_error(capsys, ["convert", "3dscannerapp", str(src), "--out", str(tmp_path / "o")])
    assert "frame_00004.jpg" in line and "truncated" in line and not (tmp_path / "o").exists()
    meta = json.loads((src / "frame_00001.json").read_text())
    meta["intrinsics"] = [1, 2, 3]
    (src / "frame_00001.json").write_text(json.dumps(meta))
    line = cli_error(capsys, ["convert", "3dscannerapp", str(src), "--out", str(tmp_path / "o")])
    assert "frame_00001.json: 'intrinsics' must hold 9 numbers" in line
    line = cli_error(capsys, ["convert", "3dscannerapp", str(tmp_path), "--out", str(tmp_path / "o")])
    assert "no frame_NNNNN.json" in line
