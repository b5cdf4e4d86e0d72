"""Stray Scanner recordings: rgb.mp4 + depth/ + odometry.csv round trip from a synthetic scene, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from _captures import assert_consistent, assert_round_trip, cli_error, render_capture, write_strayscanner

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene


@pytest.fixture(scope="module")
def cap():
    return render_capture(8)


def test_round_trip_and_axes(tmp_path, cap):
    src = write_strayscanner(tmp_path / "rec", cap, video_frames=7)  # the last odometry row has no video frame
    lines: list[str] = []
    convert("strayscanner", src, tmp_path / "out", log=lines.append)
    scene = load_scene(tmp_path / "out", require_depth=True)
    assert_round_trip(scene, cap, list(range(7)))
    assert any("1 frame(s) have no video frame and are skipped" in line for line in lines)
    assert np.abs(scene.image(3).astype(int) - cap.images[3]).mean() < 4  # H.264, nearly lossless
    assert_consistent(scene)


def test_per_frame_intrinsics_and_thinning(tmp_path, cap):
    src = write_strayscanner(tmp_path / "rec", cap)
    lines = (src / "odometry.csv").read_text().splitlines()
    K = cap.K
    extra = ", ".join(repr(float(v)) for v in (K[0, 0] * 1.002, K[1, 1], K[0, 2], K[1, 2]))
    rows = [lines[0] + ", fx, fy, cx, cy"] + [f"{line}, {extra}" for line in lines[1:]]
    (src / "odometry.csv").write_text("\n".join(rows) + "\n")
    convert("strayscanner", src, tmp_path / "out", ConvertOptions(frame_skip=2, max_fps=3), log=lambda s: None)
    scene = load_scene(tmp_path / "out")
    np.testing.assert_allclose(scene.K[0, 0], K[0, 0] * 1.002)  # odometry's per-frame columns win
    assert scene.names == ["000000.png", "000004.png"]  # skip 2 gives 0, 2, 4, 6; 3 fps keeps 0 and 4


def test_bad_inputs(tmp_path, cap, capsys):
    src = write_strayscanner(tmp_path / "rec", cap)
    text = (src / "odometry.csv").read_text().splitlines()
    text[3] = text[3].replace(",", ";", 3)
    (src / "odometry.csv").write_text("\n".join(text) + "\n")
    line = cli_error(capsys, ["convert", "strayscanner", str(src), "--out", str(tmp_path / "o")])
    assert "odometry.csv:4:" in line and not (tmp_path / "o").exists()
    src = write_strayscanner(tmp_path / "rec2", cap)
    video = src / "rgb.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    line = cli_error(capsys, ["convert", "strayscanner", str(src), "--out", str(tmp_path / "o")])
    assert "rgb.mp4: not a readable video" in line and not (tmp_path / "o").exists()
    (src / "rgb.mp4").unlink()
    line = cli_error(capsys, ["convert", "strayscanner", str(src), "--out", str(tmp_path / "o")])
    assert "rgb.mp4: file not found" in line
