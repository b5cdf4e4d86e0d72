"""Capture checks: the training envelope from the bundled weights, and each check warning when it should."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from _captures import CV_TO_ARKIT

from videomvs.capture_checks import check_scene, format_checks, training_envelope
from videomvs.data.scene import load_scene
from videomvs.synthetic import SyntheticConfig, write_scene


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    root = tmp_path_factory.mktemp("checks") / "scene"
    return write_scene(SyntheticConfig(seed=4, n_frames=24, width=192, height=160, texture_size=32, fps=10.0,
                                       min_speed=1.0, max_speed=1.5, noise_std=0.0), root, progress=False)


def _by_name(checks):
    return {c.name: c for c in checks}


def _variant(good, tmp_path, poses=None, K=None):
    root = tmp_path / "variant"
    shutil.copytree(good, root)
    if poses is not None:
        np.savetxt(root / "poses.txt", poses.reshape(len(poses), 16))
    if K is not None:
        np.savetxt(root / "K.txt", K)
    return load_scene(root)


def test_training_envelope_of_the_bundled_weights():
    env = training_envelope(None)
    assert env.input_size == (160, 128)
    assert env.hfov_deg == (55.0, 70.0) and "synthetic" in env.source
    assert env.pose_distance == (0.125, 0.325) and env.depth_range == (0.25, 20.0)


def test_a_good_capture_passes(good):
    checks = _by_name(check_scene(load_scene(good), fuse_max_depth=10.0))
    assert {n: c.status for n, c in checks.items()} == {
        "field of view": "ok", "image size": "ok", "keyframes": "ok", "baseline": "ok", "depth range": "ok",
        "pose convention": "ok"}
    assert format_checks(list(checks.values())).startswith("capture checks: all ok")


def test_wrong_pose_conventions_are_named(good, tmp_path):
    scene = load_scene(good)
    flipped = _variant(good, tmp_path, poses=scene.world_T_cam @ CV_TO_ARKIT)
    check = _by_name(check_scene(flipped))["pose convention"]
    assert check.status == "warn" and "--pose-axes opengl" in check.message
    shutil.rmtree(tmp_path / "variant")
    inverted = _variant(good, tmp_path, poses=np.linalg.inv(scene.world_T_cam))
    check = _by_name(check_scene(inverted))["pose convention"]
    assert check.status == "warn" and "world-to-camera" in check.message


def test_fov_size_depth_and_keyframe_warnings(good, tmp_path):
    scene = load_scene(good)
    K = scene.K.copy()
    K[0, 0] = K[1, 1] = 40.0  # about 135° across 192 px: an ultra-wide lens
    wide = _variant(good, tmp_path, K=K)
    checks = _by_name(check_scene(wide, fuse_max_depth=1.0))
    assert checks["field of view"].status == "warn" and "ultra-wide" in checks["field of view"].message
    depth = checks["depth range"]
    assert depth.status == "warn" and "beyond --fuse.max-depth 1 m" in depth.message
    shutil.rmtree(tmp_path / "variant")
    still = _variant(good, tmp_path, poses=np.repeat(scene.world_T_cam[:1], len(scene), axis=0))
    checks = _by_name(check_scene(still))
    assert checks["keyframes"].status == "warn" and "too few to predict" in checks["keyframes"].message
    assert "baseline" not in checks
    small = {c.name: c for c in check_scene(load_scene(good), {"arch": {}, "provenance": {"input_size": [320, 256]}})}
    assert small["image size"].status == "warn" and "upsampled" in small["image size"].message
    assert "ScanNet" in small["field of view"].message  # weights without synthetic training data


def test_convert_check_prints_the_checks(tmp_path, capsys):
    from _captures import render_capture, write_3dscannerapp

    from videomvs.cli import main

    src = write_3dscannerapp(tmp_path / "scan", render_capture(6))
    assert main(["convert", "3dscannerapp", str(src), "--out", str(tmp_path / "o"), "--check"]) == 0
    out = capsys.readouterr().out
    assert "capture checks:" in out and "pose convention: " in out and "WARN image size" in out
