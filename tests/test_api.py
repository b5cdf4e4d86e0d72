"""The public streaming API: ``videomvs.OnlineDepthPredictor.from_weights`` → ``step`` → ``Prediction``.

The README's "Python API" loop is run as written on a short synthetic scene with the bundled weights and must
give ``videomvs predict``'s keyframes and depth; every input check of ``step`` has a test.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import videomvs
from videomvs.keyframes import KeyframeEvent

README = Path(__file__).resolve().parents[1] / "README.md"
W, H = 320, 256


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """40 frames at 320×256 that move fast enough for 13 keyframes."""
    from videomvs.synthetic import SyntheticConfig, write_scene

    root = tmp_path_factory.mktemp("api") / "scene"
    return write_scene(SyntheticConfig(seed=0, n_frames=40, width=W, height=H, min_speed=1.0, max_speed=1.5),
                       root, progress=False)


@pytest.fixture(scope="module")
def frames(scene):
    """``(K, [(rgb, world_T_cam), …])`` read from the scene files without the project's scene loader."""
    K = np.loadtxt(scene / "K.txt")
    poses = np.loadtxt(scene / "poses.txt").reshape(-1, 4, 4)
    images = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in sorted((scene / "images").glob("*.png"))]
    assert len(images) == len(poses) == 40
    return K, list(zip(images, poses))


@pytest.fixture(scope="module")
def cli_run(scene, tmp_path_factory) -> Path:
    """``videomvs predict SCENE`` with the bundled fusion weights (in-process)."""
    from videomvs.cli import main

    out = tmp_path_factory.mktemp("api") / "pred"
    assert main(["predict", str(scene), "--out", str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def predictor(frames):
    return videomvs.OnlineDepthPredictor.from_weights(frames[0], image_size=(W, H))


def _readme_block() -> str:
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README's Python API section has no python block"
    return match.group(1)


def _run(predictor, stream):
    out = []
    for rgb, pose in stream:
        prediction = predictor.step(rgb, pose)
        if prediction is not None:
            out.append(prediction)
    return out


# ----------------------------------------------------------------------------------------------------------
def test_readme_loop_equals_videomvs_predict(frames, cli_run):
    code = _readme_block()
    assert "videomvs.OnlineDepthPredictor.from_weights(K, image_size=(W, H))" in code
    assert "predictor.step(rgb, world_T_cam)" in code
    K, stream = frames
    used: list[tuple[int, np.ndarray]] = []
    namespace = {"K": K, "W": W, "H": H, "stream": iter(stream),
                 "use": lambda index, depth: used.append((index, depth))}
    exec(compile(code, "README.md (Python API)", "exec"), namespace)

    with np.load(cli_run / "predictions.npz") as ref:
        frame_index, depth = ref["frame_index"], ref["depth"]
    assert len(frame_index) >= 10
    assert [index for index, _ in used] == frame_index.tolist()  # the same keyframes
    assert used[0][1].shape == (128, 160)  # the bundled weights' network size, not 320×256
    np.testing.assert_allclose(np.stack([d for _, d in used]), depth, rtol=1e-6, atol=0)
    assert namespace["predictor"].network_size == (160, 128)


def test_depth_at_input_size_matches_predicts_depth_pngs(frames, cli_run, predictor):
    predictor.reset()
    predictions = _run(predictor, frames[1])
    for p in predictions[:3]:
        full = p.depth_at_input_size()
        assert full.shape == (H, W) and full.dtype == np.float32
        png = cv2.imread(str(cli_run / "depth" / f"{p.index:05d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(np.round(full * 1000.0).astype(np.uint16), png)
        np.testing.assert_array_equal(p.depth_full((W, H)), full)  # nearest by default; no crop
        smooth = p.depth_full((W, H), interpolation="bilinear")
        assert smooth.shape == (H, W) and np.abs(smooth - full).max() > 0
        np.testing.assert_array_equal(p.K_33, predictor.network_K)
    with pytest.raises(ValueError, match="interpolation"):
        predictions[0].depth_full((W, H), interpolation="cubic")


def test_depth_at_input_size_with_crop_leaves_the_cropped_border_empty():
    from videomvs.online import Prediction

    p = Prediction(0, None, np.full((4, 4), 2.0, np.float32), np.eye(4), [], [], input_size=(10, 6), crop_xy=(2, 1))
    full = p.depth_at_input_size()
    assert full.shape == (6, 10)
    assert (full[1:5, 2:8] == 2.0).all() and full.sum() == 2.0 * 4 * 6


# ----------------------------------------------------------------------------------------------------------
def test_public_names():
    assert {"OnlineDepthPredictor", "Prediction", "KeyframeEvent", "WeightsError"} <= set(videomvs.__all__)
    for name in videomvs.__all__:
        assert getattr(videomvs, name) is not None
    from videomvs import OnlineDepthPredictor, Prediction
    from videomvs.online import OnlineDepthPredictor as Direct, Prediction as DirectPrediction

    assert OnlineDepthPredictor is Direct and Prediction is DirectPrediction
    assert set(videomvs.__all__) <= set(dir(videomvs))
    with pytest.raises(AttributeError):
        videomvs.NoSuchThing  # noqa: B018


def test_import_videomvs_and_the_cli_help_do_not_import_torch():
    code = ("import sys, videomvs, videomvs.commands.predict, videomvs.weights; "
            "assert 'torch' not in sys.modules, 'torch imported'; videomvs.OnlineDepthPredictor; "
            "assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_from_weights_defaults_to_the_weights_network_size(frames):
    from videomvs.weights import bundled_weights, load_weights, network_input_size, read_metadata

    meta = read_metadata(bundled_weights("fusion"))
    assert network_input_size(meta) == (160, 128) and network_input_size({}) == (320, 256)
    predictor = videomvs.OnlineDepthPredictor.from_weights(frames[0], (W, H))
    assert predictor.network_size == (160, 128) and predictor.is_fusion
    assert predictor.nonfinite_pose == "error"
    # the constructor picks the same size from a loaded model's metadata
    direct = videomvs.OnlineDepthPredictor(load_weights(bundled_weights("pair")), frames[0], (W, H))
    assert direct.network_size == (160, 128) and not direct.is_fusion
    pair = videomvs.OnlineDepthPredictor.from_weights(frames[0], (W, H), network="pair", network_size=(64, 64))
    assert pair.network_size == (64, 64) and not pair.is_fusion
    with pytest.raises(ValueError, match="unknown dtype"):
        videomvs.OnlineDepthPredictor.from_weights(frames[0], (W, H), dtype="float16")


# ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "image, match",
    [
        (np.zeros((H, W, 3), np.float32) + 0.5, "uint8.*0..1"),
        (np.zeros((H // 2, W // 2, 3), np.uint8), r"shape \(128, 160, 3\)"),
        (np.zeros((W, H, 3), np.uint8), "swapped"),
        (np.zeros((H, W, 4), np.uint8), "RGBA"),
        (np.zeros((3, H, W), np.uint8), "channels first"),
        (np.zeros((H, W), np.uint8), r"shape \(256, 320\)"),
        ([[0]], "list"),
    ],
    ids=["float-0..1", "wrong-size", "transposed-size", "rgba", "chw", "grey", "not-an-array"],
)
def test_step_rejects_bad_images(predictor, frames, image, match):
    predictor.reset()
    with pytest.raises(ValueError, match=match):
        predictor.step(image, frames[1][0][1])
    assert predictor.last_event is None and len(predictor.buffer) == 0  # nothing changed


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("case, match", [
    ("transposed", "last row.*transposed"),
    ("scaled", "not orthonormal"),
    ("sheared", "not orthonormal"),
    ("reflection", "determinant"),
    ("nan", "NaN"),
    ("inf", "NaN or inf"),
    ("3x4", "3×4"),
    ("text", "4×4 array"),
])
def test_step_rejects_bad_poses(predictor, frames, case, match):
    pose = np.eye(4)
    pose[:3, :3] = _rotation_z(0.3)
    pose[:3, 3] = [1.0, 2.0, 0.5]
    if case == "transposed":
        pose = pose.T
    elif case == "scaled":
        pose[:3, :3] *= 1.01
    elif case == "sheared":
        pose[0, 1] += 0.05
    elif case == "reflection":
        pose[:3, 2] *= -1.0
    elif case == "nan":
        pose[0, 3] = np.nan
    elif case == "inf":
        pose[:] = -np.inf
    elif case == "3x4":
        pose = pose[:3]
    elif case == "text":
        pose = "identity"
    predictor.reset()
    with pytest.raises(ValueError, match=match):
        predictor.step(frames[1][0][0], pose)
    assert predictor.last_event is None and len(predictor.buffer) == 0


def test_missing_poses(predictor, frames):
    """None always means tracking lost; NaN does too with nonfinite_pose="lost" (the poses.txt convention)."""
    rgb, pose = frames[1][0]
    predictor.reset()
    assert predictor.step(rgb, None) is None and predictor.last_event is KeyframeEvent.POSE_MISSING
    predictor.step(rgb, pose)
    assert predictor.last_event is KeyframeEvent.FIRST
    lenient = videomvs.OnlineDepthPredictor(predictor.model, frames[0], (W, H), nonfinite_pose="lost")
    assert lenient.step(rgb, np.full((4, 4), np.nan)) is None and lenient.last_event is KeyframeEvent.POSE_MISSING
    # more than lost_after frames without a pose: buffer and fusion state are dropped
    short = videomvs.OnlineDepthPredictor(predictor.model, frames[0], (W, H), lost_after=2)
    _run(short, frames[1][:12])
    assert short.state is not None and len(short.buffer) > 1
    for _ in range(3):
        short.step(rgb, None)
    assert short.last_event is KeyframeEvent.TRACKING_LOST and short.state is None and len(short.buffer) == 0


def test_bad_intrinsics(predictor, frames):
    with pytest.raises(ValueError, match="3×3"):
        videomvs.OnlineDepthPredictor.from_weights(np.eye(4), (W, H))
    rgb, pose = frames[1][0]
    bad = frames[0].copy()
    bad[0, 0] = -bad[0, 0]
    predictor.reset()
    with pytest.raises(ValueError, match="fx, fy > 0"):
        predictor.step(rgb, pose, K_33=bad)
    with pytest.raises(ValueError, match="NaN"):
        predictor.step(rgb, pose, K_33=np.full((3, 3), np.nan))
    assert predictor.last_event is None


def test_per_frame_intrinsics(predictor, frames):
    """step(K_33=…) per frame gives what a predictor built with that K gives; the default K is the constructor's."""
    K, stream = frames
    stream = stream[:16]
    K2 = K.copy()
    K2[0, 0] *= 1.1
    K2[1, 1] *= 1.1
    K2[0, 2] += 3.0
    predictor.reset()
    default = _run(predictor, stream)
    predictor.reset()
    same = [p for p in (predictor.step(rgb, pose, K_33=K) for rgb, pose in stream) if p is not None]
    predictor.reset()
    per_frame = [p for p in (predictor.step(rgb, pose, K_33=K2) for rgb, pose in stream) if p is not None]
    built = _run(videomvs.OnlineDepthPredictor(predictor.model, K2, (W, H)), stream)
    assert len(default) == len(per_frame) == len(built) >= 3
    for a, b in zip(default, same):
        np.testing.assert_array_equal(a.depth, b.depth)
    for a, b, c in zip(default, per_frame, built):
        np.testing.assert_array_equal(b.depth, c.depth)
        np.testing.assert_array_equal(b.K_33, c.K_33)
        assert not np.array_equal(a.K_33, b.K_33) and np.abs(a.depth - b.depth).max() > 1e-4


def test_reset_starts_a_new_sequence(predictor, frames):
    stream = frames[1][:16]
    predictor.reset()
    first = _run(predictor, stream)
    assert predictor.state is not None and len(predictor.buffer) > 1 and len(first) >= 3
    predictor.reset()
    assert predictor.state is None and len(predictor.buffer) == 0 and predictor.last_event is None
    rgb, pose = stream[0]
    assert predictor.step(rgb, pose) is None
    assert predictor.last_event is KeyframeEvent.FIRST and len(predictor.buffer) == 1 and predictor.state is None
    again = _run(predictor, stream[1:])
    assert [p.index for p in again] == [p.index for p in first]  # the frame counter restarted at 0
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a.depth, b.depth)  # no state carried over from the first run
