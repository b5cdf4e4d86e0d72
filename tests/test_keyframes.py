"""Keyframe buffer: pose distance and penalties by hand, the official HoloLens index files, tracking loss."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import translation_poses
from videomvs.cli import main as cli_main
from videomvs.data.scene import load_scene
from videomvs.keyframes import (
    TRACKING_LOST_LINE,
    KeyframeBuffer,
    KeyframeEvent,
    keyframe_lines,
    measurement_penalty,
    pose_distance_np,
    simulate_keyframes,
)

VIDEOMVS = Path(sys.executable).with_name("videomvs")
E = KeyframeEvent


def _rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return pose


def _at(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[0, 3] = x
    return pose


# ---------------------------------------------------------------------------------------------------------------
# pose distance and penalty


def test_pose_distance_by_hand():
    assert pose_distance_np(np.eye(4), np.eye(4)) == (0.0, 0.0, 0.0)
    b = np.eye(4)
    b[:3, 3] = [0.3, 0.4, 0.0]
    combined, R, t = pose_distance_np(np.eye(4), b)
    assert (R, t) == (0.0, pytest.approx(0.5)) and combined == pytest.approx(0.5)
    # 90° about z: trace 1, R = sqrt(2 (1 − 1/3)) = sqrt(4/3)
    combined, R, t = pose_distance_np(np.eye(4), _rot_z(90))
    assert R == pytest.approx(math.sqrt(4 / 3)) and t == pytest.approx(0.0, abs=1e-15)
    assert combined == pytest.approx(math.sqrt(4 / 3))
    # the translation is measured in the frame of the first camera: inv(A)·B
    a = _rot_z(90)
    a[:3, 3] = [1.0, 0.0, 0.0]
    b = _rot_z(90)
    b[:3, 3] = [1.0, 2.0, 0.0]
    combined, R, t = pose_distance_np(a, b)
    rel = np.linalg.inv(a) @ b
    np.testing.assert_allclose(rel[:3, 3], [2.0, 0.0, 0.0], atol=1e-12)
    assert t == pytest.approx(2.0) and R == pytest.approx(0.0, abs=1e-7)


def test_penalty_by_hand():
    assert measurement_penalty(0.15, 0.0) == 0.0
    assert measurement_penalty(0.10, 0.0) == pytest.approx(5 * 0.05**2)  # below the optimum: ×5
    assert measurement_penalty(0.25, 0.0) == pytest.approx(0.10**2)
    assert measurement_penalty(0.25, 0.2) == pytest.approx(0.10**2 + 0.2**2)


# ---------------------------------------------------------------------------------------------------------------
# the buffer


def test_push_events_and_measurement_order():
    buf = KeyframeBuffer()
    assert buf.push(0, _at(0.0), payload="p0", name="a") is E.FIRST
    assert buf.push(1, _at(0.05)) is E.NOT_KEYFRAME  # 0.05 < 0.1 from the newest keyframe
    assert buf.push(2, _at(0.12)) is E.KEYFRAME
    assert buf.push(3, _at(0.2)) is E.NOT_KEYFRAME  # 0.08 from keyframe 2, although 0.2 from keyframe 0
    for i, x in [(4, 0.25), (5, 0.36), (6, 0.55)]:
        assert buf.push(i, _at(x)) is E.KEYFRAME
    assert len(buf) == 5 and buf.newest().index == 6
    assert buf.entries[0].payload == "p0" and buf.entries[0].name == "a"
    # distances from x = 0.55: 0.55, 0.43, 0.30, 0.19 -> penalties 0.16, 0.0784, 0.0225, 0.0016
    np.testing.assert_allclose(buf.penalties(), [0.4**2, 0.28**2, 0.15**2, 0.04**2], atol=1e-12)
    assert [e.index for e in buf.measurement_frames(1)] == [5]
    assert [e.index for e in buf.measurement_frames(2)] == [5, 4]  # best first, then second best
    assert sorted(e.index for e in buf.measurement_frames(3)) == [2, 4, 5]
    assert sorted(e.index for e in buf.measurement_frames(10)) == [0, 2, 4, 5]  # at most len − 1
    with pytest.raises(ValueError):
        buf.measurement_frames(0)


def test_buffer_keeps_the_last_entries():
    buf = KeyframeBuffer(buffer_size=3)
    for i in range(6):
        buf.push(i, _at(0.2 * i))
    assert [e.index for e in buf.entries] == [3, 4, 5]
    buf.clear()
    assert len(buf) == 0 and buf.measurement_frames(2) == []
    with pytest.raises(IndexError):
        buf.newest()


def test_tracking_lost_after_31_missing_poses():
    poses = np.concatenate([translation_poses(5), np.full((32, 4, 4), np.nan), translation_poses(4) + 0.0])
    poses[37:, 1, 3] = 5.0  # somewhere else after the loss
    steps = simulate_keyframes(poses, 2)
    events = [s.event for s in steps]
    assert events[:5] == [E.FIRST] + [E.KEYFRAME] * 4
    assert events[5:35] == [E.POSE_MISSING] * 30
    assert events[35] is E.TRACKING_LOST  # the 31st missing pose in a row
    assert events[36] is E.STILL_LOST
    assert events[37:] == [E.FIRST] + [E.KEYFRAME] * 3  # the buffer restarts from scratch
    assert steps[38].measurement_indices == (37,)
    assert steps[40].measurement_indices == (39, 38)  # nothing from before the loss
    names = [f"f{i}" for i in range(len(poses))]
    lines = keyframe_lines(poses, 1, names=names)
    assert lines == ["f1 f0", "f2 f1", "f3 f2", "f4 f3", TRACKING_LOST_LINE, "f38 f37", "f39 f38", "f40 f39"]


def test_thirty_missing_poses_do_not_lose_tracking():
    buf = KeyframeBuffer()
    buf.push(0, _at(0.0))
    buf.push(1, _at(0.15))
    for i in range(2, 32):
        assert buf.push(i, np.full((4, 4), np.nan)) is E.POSE_MISSING
    assert buf.missing_count == 30
    assert buf.push(32, _at(0.3)) is E.KEYFRAME
    assert buf.missing_count == 0
    assert [e.index for e in buf.measurement_frames(2)] == [1, 0]


def test_lost_from_the_start_gives_no_tracking_lost_line():
    poses = np.concatenate([np.full((35, 4, 4), np.inf), translation_poses(2)])
    steps = simulate_keyframes(poses, 2)
    assert [s.event for s in steps[29:35]] == [E.POSE_MISSING] + [E.STILL_LOST] * 5
    assert keyframe_lines(poses, 2) == ["36 35"]


# ---------------------------------------------------------------------------------------------------------------
# the official index files


@pytest.fixture(scope="module")
def hololens(hololens_dir):
    return load_scene(hololens_dir, check_files=False)


def _official(hololens_dir: Path, n: int) -> list[str]:
    return (hololens_dir / "indices" / f"keyframe+hololens-dataset+000+nmeas+{n}").read_text().splitlines()


@pytest.mark.parametrize("n", [1, 2, 3])
def test_hololens_matches_the_official_index_files(hololens, hololens_dir, n):
    ours = keyframe_lines(hololens, n)
    official = _official(hololens_dir, n)
    assert len(ours) == len(official) == 286
    assert [line.split()[0] for line in ours] == [line.split()[0] for line in official]
    assert [set(line.split()[1:]) for line in ours] == [set(line.split()[1:]) for line in official]
    if n <= 2:  # for n ≤ 2 argpartition's order is fully determined: best first
        assert ours == official


def test_hololens_first_keyframe_has_one_measurement_frame(hololens):
    steps = simulate_keyframes(hololens.world_T_cam, 2)
    first = next(s for s in steps if s.event is E.KEYFRAME)
    assert (first.index, first.measurement_indices) == (6, (0,))  # as the conformance fixture: keyframe 6, frame 0


def test_cli_writes_the_official_file(hololens_dir, tmp_path):
    out = tmp_path / "sub" / "index"
    proc = subprocess.run(
        [str(VIDEOMVS), "keyframes", str(hololens_dir), "--measurement-frames", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "286 keyframes" in proc.stdout
    official = hololens_dir / "indices" / "keyframe+hololens-dataset+000+nmeas+2"
    assert out.read_bytes() == official.read_bytes()


def test_cli_tracking_lost_line(scene_factory, tmp_path, capsys):
    poses = np.concatenate([translation_poses(3), np.full((31, 4, 4), np.nan), translation_poses(2)])
    root = scene_factory(n=len(poses), width=8, height=6, depth=False, poses=poses, K=np.diag([5.0, 5.0, 1.0]))
    out = tmp_path / "index"
    assert cli_main(["keyframes", str(root), "--measurement-frames", "2", "--out", str(out)]) == 0
    assert out.read_text() == f"00001.png 00000.png\n00002.png 00001.png 00000.png\n{TRACKING_LOST_LINE}\n00035.png 00034.png\n"
    assert "tracking lost 1 times" in capsys.readouterr().out


def test_cli_rejects_zero_measurement_frames(scene_factory, tmp_path, capsys):
    out = tmp_path / "index"
    assert cli_main(["keyframes", str(scene_factory()), "--measurement-frames", "0", "--out", str(out)]) == 2
    assert "--measurement-frames must be at least 1" in capsys.readouterr().err
    assert not out.exists()


def test_keyframe_settings_have_one_home(tmp_path, capsys):
    """The buffer, the online predictor and ``videomvs keyframes`` take their defaults from KeyframeSettings;
    single fields override them; bad values are refused (the CLI with exit status 2)."""
    import dataclasses

    from videomvs.cli import main, parse_config
    from videomvs.commands.keyframes import KeyframesConfig
    from videomvs.keyframes import KeyframeSettings
    from videomvs.models import build_network
    from videomvs.online import OnlineDepthPredictor

    defaults = KeyframeSettings()
    assert KeyframeBuffer().settings == defaults
    assert KeyframeBuffer(defaults, buffer_size=3).settings == dataclasses.replace(defaults, buffer_size=3)
    cfg = parse_config("keyframes", KeyframesConfig, ["scene", "--out", "kf.txt"], "keyframes")
    assert cfg.buffer == defaults
    cfg = parse_config("keyframes", KeyframesConfig, ["scene", "--out", "kf.txt", "--optimal-t", "0.2",
                                                      "--lost-after", "5"], "keyframes")
    assert cfg.buffer == dataclasses.replace(defaults, optimal_t=0.2, lost_after=5)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    predictor = OnlineDepthPredictor(build_network("pair", n_planes=8, hyper_channels=4), K, (64, 64),
                                     network_size=(64, 64), dtype="float32-exact", lost_after=2)
    assert predictor.keyframe_settings == dataclasses.replace(defaults, lost_after=2)
    assert predictor.buffer.lost_after == 2
    with pytest.raises(ValueError, match="buffer_size must be at least 2"):
        KeyframeSettings(buffer_size=1)
    with pytest.raises(TypeError):
        KeyframeBuffer(buffer_sise=3)
    with pytest.raises(SystemExit) as exit_info:  # refused while the options are parsed
        main(["keyframes", str(tmp_path), "--out", str(tmp_path / "kf.txt"), "--buffer-size", "1"])
    assert exit_info.value.code == 2 and "buffer_size must be at least 2" in capsys.readouterr().err
    assert not (tmp_path / "kf.txt").exists()
