"""ARKitScenes lowres_wide sequences: world-to-camera .traj, per-frame .pincam, round trip and bad input."""

from __future__ import annotations

import pytest
from _captures import assert_consistent, assert_round_trip, cli_error, render_capture, write_arkitscenes

from videomvs.convert import convert
from videomvs.data.scene import load_scene


@pytest.fixture(scope="module")
def cap():
    return render_capture(8)


def test_round_trip_direction_and_axes(tmp_path, cap):
    write_arkitscenes(tmp_path / "Validation", cap)
    traj = tmp_path / "Validation" / "41069025" / "lowres_wide.traj"
    lines = traj.read_text().splitlines()
    traj.write_text("\n".join(lines[:-1]) + "\n")  # the last frame has no pose
    log: list[str] = []
    convert("arkitscenes", tmp_path / "Validation", tmp_path / "out", log=log.append)
    scene = load_scene(tmp_path / "out" / "41069025", require_depth=True)
    assert_round_trip(scene, cap, list(range(7)))
    assert any("1 frame(s) have no pose within 0.02 s" in line for line in log)
    assert_consistent(scene, wrong="flip")
    assert_consistent(scene, wrong="invert")  # reading .traj as camera-to-world would fail the check


def test_bad_inputs(tmp_path, cap, capsys):
    seq = write_arkitscenes(tmp_path / "raw", cap)
    traj = seq / "lowres_wide.traj"
    lines = traj.read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:5])
    traj.write_text("\n".join(lines) + "\n")
    line = cli_error(capsys, ["convert", "arkitscenes", str(seq), "--out", str(tmp_path / "o")])
    assert "lowres_wide.traj:3: expected 7 numbers, found 5" in line
    assert not list((tmp_path / "o").glob("*")) if (tmp_path / "o").exists() else True  # nothing written
    seq = write_arkitscenes(tmp_path / "raw2", cap)
    pincam = sorted((seq / "lowres_wide_intrinsics").iterdir())[1]
    pincam.write_text("64 48 fifty\n")
    line = cli_error(capsys, ["convert", "arkitscenes", str(seq), "--out", str(tmp_path / "o")])
    assert f"{pincam.name}:1:" in line
    depth = sorted((seq / "lowres_depth").iterdir())[0]
    depth.write_bytes(depth.read_bytes()[:30])
    pincam.write_text(sorted((seq / "lowres_wide_intrinsics").iterdir())[0].read_text())
    line = cli_error(capsys, ["convert", "arkitscenes", str(seq), "--out", str(tmp_path / "o")])
    assert f"lowres_depth/{depth.name}: not a readable" in line
    assert not list((tmp_path / "o").iterdir())  # the partial scene was removed
