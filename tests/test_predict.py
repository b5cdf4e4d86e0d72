"""End-to-end: ``videomvs predict`` with official-format recipe weights equals the official online pipelines."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from _conformance import HOLOLENS, VIDEOMVS, build_official_weights, fixture, rel_error


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    return build_official_weights(tmp_path_factory.mktemp("official"))


def _predict(args, check=True):
    proc = subprocess.run(VIDEOMVS + ["predict"] + [str(a) for a in args] + ["--threads", "2", "--no-progress"],
                          capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def _load(out):
    with np.load(out / "predictions.npz") as data:
        return {k: data[k] for k in data.files}


def _check_choices(pred, ref):
    names = [str(n) for n in ref["frame_files"][ref["keyframe_index"]]]
    assert list(pred["names"]) == names
    np.testing.assert_array_equal(pred["frame_index"], ref["keyframe_index"])
    np.testing.assert_array_equal(pred["measurement_index"], ref["measurement_index"])  # with order, −1 padded
    np.testing.assert_array_equal(pred["K"], ref["K_full"])
    np.testing.assert_array_equal(pred["world_T_cam"].astype(np.float32), ref["keyframe_pose"])


@pytest.mark.shared
@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float32-exact"])
def test_predict_pair_float32_equals_official(weights, tmp_path, dtype):
    """Both float32 paths (prepared: folded, fused, packed; exact: the network as it is) reproduce the official
    pipeline within the fixture's tolerances; the precision is printed and recorded."""
    out = tmp_path / "pair"
    proc = _predict([HOLOLENS, "--out", out, "--weights", weights["pair"], "--max-frames", 21, "--dtype", dtype])
    assert "abs_rel" in proc.stdout  # the printed metrics table
    assert f"precision: {dtype} (requested)" in proc.stdout
    recorded = json.loads((out / "config.json").read_text())["precision"]
    assert recorded["dtype"] == dtype and recorded["prepared"] == (dtype == "float32")
    ref = fixture("pairnet_hololens.npz")
    pred = _load(out)
    _check_choices(pred, ref)
    for p in range(len(ref["depth"])):
        r = rel_error(pred["depth"][p], ref["depth"][p])
        assert r.max() <= 1e-2 and np.median(r) <= 3e-4, f"prediction {p}: {r.max():.3g} / {np.median(r):.3g}"
    # the other outputs
    assert len(list((out / "depth").glob("*.png"))) == 12 and len(list((out / "preview").glob("*.png"))) == 12
    import cv2

    mm = cv2.imread(str(out / "depth" / f"{pred['names'][0][:-4]}.png"), cv2.IMREAD_UNCHANGED)
    assert mm.dtype == np.uint16 and mm.shape == (360, 540)
    assert abs(np.median(mm) / 1000.0 - np.median(pred["depth"][0])) < 0.05
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_frames"] == 12 and set(metrics["mean"]) >= {"abs_rel", "delta1", "rmse"}
    lines = (out / "keyframes.txt").read_text().splitlines()
    official = (HOLOLENS / "indices" / "keyframe+hololens-dataset+000+nmeas+2").read_text().splitlines()
    assert lines == [line.strip() for line in official[: len(lines)]]
    config = json.loads((out / "config.json").read_text())
    assert config["network_resolved"] == "pair" and config["measurement_frames"] == 2


@pytest.mark.shared
@pytest.mark.slow
def test_predict_fusion_float64_end_to_end(weights, tmp_path):
    out = tmp_path / "fusion64"
    _predict([HOLOLENS, "--out", out, "--weights", weights["fusion"], "--max-frames", 21, "--dtype", "float64"])
    ref = fixture("fusionnet_hololens.npz")
    ref64 = fixture("fusionnet_hololens_float64.npz")
    pred = _load(out)
    _check_choices(pred, ref)
    for p in range(12):
        r = rel_error(pred["depth"][p], ref64["depth"][p])
        assert r.max() <= 1e-5, f"prediction {p}: max r {r.max():.3g}"


@pytest.mark.shared
def test_predict_fusion_float32_first_prediction(weights, tmp_path):
    out = tmp_path / "fusion32"
    _predict([HOLOLENS, "--out", out, "--weights", weights["fusion"], "--max-frames", 8, "--dtype", "float32"])
    ref = fixture("fusionnet_hololens.npz")
    pred = _load(out)
    assert pred["frame_index"][0] == ref["keyframe_index"][0]
    r = rel_error(pred["depth"][0], ref["depth"][0])
    assert r.max() <= 1e-2 and np.median(r) <= 3e-4


@pytest.mark.shared
@pytest.mark.slow
def test_predict_bulk_mode_with_official_index_file(weights, tmp_path):
    index = tmp_path / "index.txt"
    official = (HOLOLENS / "indices" / "keyframe+hololens-dataset+000+nmeas+2").read_text().splitlines()
    index.write_text("\n".join(official[:4]) + "\n")
    out = tmp_path / "bulk"
    _predict([HOLOLENS, "--out", out, "--weights", weights["pair"], "--keyframes", index, "--dtype", "float32"])
    pred = _load(out)
    ref = fixture("pairnet_hololens.npz")
    assert len(pred["names"]) == 4
    for p in range(4):
        assert rel_error(pred["depth"][p], ref["depth"][p]).max() <= 1e-2


@pytest.mark.shared
def test_predict_rejects_bad_input_before_writing(weights, tmp_path):
    out = tmp_path / "never"
    bad_index = tmp_path / "bad.txt"
    bad_index.write_text("00009.png 00003.png\n00012.png nosuch.png\n")
    proc = _predict([HOLOLENS, "--out", out, "--weights", weights["pair"], "--keyframes", bad_index], check=False)
    assert proc.returncode == 2 and "line 2" in proc.stderr and "Traceback" not in proc.stderr
    proc = _predict([HOLOLENS, "--out", out, "--weights", weights["fusion"], "--network", "pair"], check=False)
    assert proc.returncode == 2 and "fusion" in proc.stderr and "Traceback" not in proc.stderr
    proc = _predict([tmp_path / "missing-scene", "--out", out, "--weights", weights["pair"]], check=False)
    assert proc.returncode == 2 and "missing-scene" in proc.stderr and "Traceback" not in proc.stderr
    proc = _predict([HOLOLENS, "--out", out, "--weights", tmp_path / "nope.safetensors"], check=False)
    assert proc.returncode == 2 and "nope.safetensors" in proc.stderr
    proc = _predict([HOLOLENS, "--out", out, "--weights", weights["pair"], "--size", "300x256"], check=False)
    assert proc.returncode == 2 and "multiples of 32" in proc.stderr
    assert not out.exists()


@pytest.mark.shared
def test_crop_predictions_are_scored_on_the_cropped_region(tmp_path):
    import torch

    from videomvs.models import build_network
    from videomvs.weights import save_weights

    torch.manual_seed(0)
    w = save_weights(build_network("pair", hyper_channels=4, n_planes=8), tmp_path / "w.safetensors",
                     provenance={"source": "test"})
    out = tmp_path / "crop"
    _predict([HOLOLENS, "--out", out, "--weights", w, "--max-frames", 12, "--crop"])
    import cv2

    pred = _load(out)
    np.testing.assert_array_equal(pred["crop_xy"], [45, 0])  # 540×360 → aspect 1.25 → 450 wide
    first = cv2.imread(str(out / "depth" / f"{pred['names'][0][:-4]}.png"), cv2.IMREAD_UNCHANGED)
    assert first.shape == (360, 450)
    by_predict = json.loads((out / "metrics.json").read_text())
    proc = subprocess.run(VIDEOMVS + ["evaluate", str(out), str(HOLOLENS)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    by_evaluate = json.loads((out / "metrics.json").read_text())
    assert by_evaluate["mean"] == pytest.approx(by_predict["mean"], rel=1e-9)


def test_default_network_size_comes_from_the_weights():
    from videomvs.commands.export_weights import _inference_size
    from videomvs.commands.predict import default_input_size

    assert default_input_size({"provenance": {"input_size": [160, 128]}}) == "160x128"
    assert default_input_size({"provenance": {}}) == "320x256"
    # trained on 128×128 crops → tested on whole 5:4 frames at the same pixel scale, like the paper's 256² → 320×256
    assert _inference_size({"preset": "small"}) == [160, 128]
    assert _inference_size({"preset": "paper"}) == [320, 256]
    assert _inference_size({"config": json.dumps({"data": {"image_size": "96x96"}})}) == [128, 96]
