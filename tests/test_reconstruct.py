"""``videomvs reconstruct``: a synthetic capture in each app's format to a mesh in one command; output rules."""

from __future__ import annotations

import numpy as np
import pytest
from _captures import (
    render_capture,
    write_3dscannerapp,
    write_arkitscenes,
    write_mp4,
    write_record3d,
    write_strayscanner,
    write_tum_trajectory,
)

from videomvs.cli import main

QUIET = ["--predict.no-progress", "--fuse.no-progress", "--video.no-progress"]


@pytest.fixture(scope="module")
def cap():
    return render_capture(10)


def _capture(fmt, tmp_path, cap) -> tuple[str, list[str]]:
    """SRC and extra arguments of a capture of format ``fmt``."""
    if fmt == "3dscannerapp":
        return str(write_3dscannerapp(tmp_path / "scan", cap)), []
    if fmt == "strayscanner":
        return str(write_strayscanner(tmp_path / "rec", cap)), []
    if fmt == "record3d":
        return str(write_record3d(tmp_path / "desk.r3d", cap)), []
    if fmt == "arkitscenes":
        return str(write_arkitscenes(tmp_path / "raw", cap)), []
    write_mp4(tmp_path / "walk.mp4", cap.images, cap.fps)
    np.savetxt(tmp_path / "K.txt", cap.K)
    traj = write_tum_trajectory(tmp_path / "traj.txt", cap, axes="opengl")
    return str(tmp_path / "walk.mp4"), ["--conversion.poses", str(traj), "--conversion.intrinsics-file",
                                        str(tmp_path / "K.txt"), "--conversion.pose-axes", "opengl"]


@pytest.mark.parametrize("fmt", ["3dscannerapp", "strayscanner", "record3d", "arkitscenes", "video"])
def test_capture_to_mesh(tmp_path, cap, capsys, fmt):
    import open3d as o3d

    src, extra = _capture(fmt, tmp_path, cap)
    out = tmp_path / "result"
    assert main(["reconstruct", src, "--out", str(out), "--format", fmt, *QUIET, *extra]) == 0
    text = capsys.readouterr().out
    mesh = o3d.io.read_triangle_mesh(str(out / "mesh" / "mesh.ply"))
    assert len(mesh.triangles) > 100
    assert len(list(out.glob("scene/**/poses.txt"))) == 1  # arkitscenes: scene/<video_id>/
    for rel in ("prediction/predictions.npz", "mesh/mesh_preview.png", "video.mp4",
                "capture_checks.txt", "recording.rrd", "mesh.rrd"):
        assert (out / rel).is_file(), rel
    for rel in ("mesh/mesh.ply", "mesh/mesh_preview.png", "video.mp4", "capture_checks.txt", "prediction"):
        assert f"  {out / rel}   " in text  # the closing list names the final paths
    assert "reconstruct-tmp" not in text  # the stages' messages name the final paths
    assert "[1/4] convert" in text and "[4/4] video" in text and "capture checks:" in text
    pose = (out / "capture_checks.txt").read_text()
    assert ("ok   pose convention" in pose) == (fmt != "video")  # a video has no depth to check against
    assert ("no depth in the scene" in pose) == (fmt == "video")


def test_output_rules(tmp_path, cap, capsys):
    src = write_3dscannerapp(tmp_path / "scan", cap)
    out = tmp_path / "result"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    args = ["reconstruct", str(src), "--out", str(out), "--format", "3dscannerapp", "--no-make-video", "--no-rerun",
            *QUIET]
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err
    (src / "frame_00004.json").write_text("{")  # a bad capture: nothing is written
    assert main([*args, "--overwrite"]) == 2
    assert "frame_00004.json: not valid JSON" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    assert main(["reconstruct", str(src), "--out", str(src), "--format", "3dscannerapp"]) == 2
    assert "is the input" in capsys.readouterr().err
    assert main(["reconstruct", str(src), "--out", str(tmp_path / "r2"), "--conversion.max-fps", "5"]) == 2
    assert "need --format" in capsys.readouterr().err and not (tmp_path / "r2").exists()
