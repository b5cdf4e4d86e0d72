"""Video files with poses: TUM-style trajectories (OpenCV or OpenGL axes) or one 4x4 per frame, thinning, errors."""

from __future__ import annotations

import numpy as np
import pytest
from _captures import CV_TO_ARKIT, assert_round_trip, cli_error, render_capture, write_mp4, write_tum_trajectory

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene


@pytest.fixture(scope="module")
def cap():
    return render_capture(8)


@pytest.fixture()
def clip(tmp_path, cap):
    write_mp4(tmp_path / "walk.mp4", cap.images, cap.fps)
    np.savetxt(tmp_path / "K.txt", cap.K)
    return tmp_path / "walk.mp4"


@pytest.mark.parametrize("axes", ["opencv", "opengl"])
def test_tum_trajectory(tmp_path, cap, clip, axes):
    poses = write_tum_trajectory(tmp_path / "traj.txt", cap, axes=axes)
    options = ConvertOptions(poses=poses, intrinsics_file=tmp_path / "K.txt", pose_axes=axes)
    convert("video", clip, tmp_path / "out", options, log=lambda s: None)
    scene = load_scene(tmp_path / "out")
    assert_round_trip(scene, cap, list(range(8)), depth=False)
    assert np.abs(scene.image(5).astype(int) - cap.images[5]).mean() < 4
    if axes == "opengl":  # the same OpenGL poses read as OpenCV are the flipped cameras
        convert("video", clip, tmp_path / "wrong", ConvertOptions(poses=poses, intrinsics_file=tmp_path / "K.txt"),
                log=lambda s: None)
        np.testing.assert_allclose(load_scene(tmp_path / "wrong").world_T_cam, scene.world_T_cam @ CV_TO_ARKIT,
                                   atol=1e-6)


def test_per_frame_poses_offset_and_thinning(tmp_path, cap, clip):
    rows = [p.reshape(-1) for p in cap.world_T_cam[:6]] + [np.full(16, np.nan)]  # 7 poses for 8 frames, one lost
    np.savetxt(tmp_path / "poses.txt", np.stack(rows))
    log: list[str] = []
    options = ConvertOptions(poses=tmp_path / "poses.txt", intrinsics=tuple(cap.K[[0, 1, 0, 1], [0, 1, 2, 2]]))
    convert("video", clip, tmp_path / "out", options, log=log.append)
    assert_round_trip(load_scene(tmp_path / "out"), cap, list(range(6)), depth=False)
    assert any("2 frame(s) have no pose" in line for line in log)
    traj = write_tum_trajectory(tmp_path / "traj.txt", cap, t0=500.0)
    options = ConvertOptions(poses=traj, intrinsics_file=tmp_path / "K.txt", time_offset=500.3, max_fps=5)
    convert("video", clip, tmp_path / "late", options, log=lambda s: None)
    late = load_scene(tmp_path / "late")  # video frame i at 500.3 + i/10 s: trajectory frame i + 3
    assert late.names == ["000000.png", "000002.png", "000004.png"]
    np.testing.assert_allclose(late.world_T_cam, cap.world_T_cam[[3, 5, 7]], atol=1e-6)


def test_bad_inputs(tmp_path, cap, clip, capsys):
    base = ["convert", "video", str(clip), "--out", str(tmp_path / "o")]
    assert "needs the camera poses: --poses" in cli_error(capsys, base + ["--intrinsics-file", str(tmp_path / "K.txt")])
    traj = write_tum_trajectory(tmp_path / "traj.txt", cap)
    lines = traj.read_text().splitlines()
    lines[4] = lines[4] + " 7"
    traj.write_text("\n".join(lines) + "\n")
    line = cli_error(capsys, base + ["--poses", str(traj), "--intrinsics-file", str(tmp_path / "K.txt")])
    assert "traj.txt:5: expected 8 numbers, found 9" in line
    write_tum_trajectory(traj, cap)
    clip.write_bytes(clip.read_bytes()[: clip.stat().st_size // 2])
    line = cli_error(capsys, base + ["--poses", str(traj), "--intrinsics-file", str(tmp_path / "K.txt")])
    assert "walk.mp4: not a readable video" in line and not (tmp_path / "o").exists()
