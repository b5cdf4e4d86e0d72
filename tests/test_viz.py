"""Tests of videomvs.viz (colour maps, strips, mp4 writer, rerun recordings) and the video command."""

from __future__ import annotations

from pathlib import Path

import cv2
import imageio.v2 as imageio
import matplotlib
import numpy as np
import pytest

from videomvs.cli import main
from videomvs.commands.video import default_depth_max
from videomvs.io_utils import save_npz_atomic
from videomvs.viz.colormap import (
    BLANK_RGB,
    ERROR_INVALID_RGB,
    abs_depth_error,
    add_colorbar,
    colorbar_height,
    colorize_depth,
    colorize_error,
    colormap_lut,
    strip_image,
)
from videomvs.viz.rerun_log import log_frame, log_mesh, open_recording
from videomvs.viz.video import Mp4Writer, pad_to_even, write_mp4


def mpl_rgb(name: str, x: float) -> np.ndarray:
    return np.round(np.asarray(matplotlib.colormaps[name](x)[:3]) * 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------------------------
# colour maps and strips


def test_colorize_depth_range_clipping_and_invalid():
    depth = np.array([[1.0, 3.0, 2.0], [0.0, np.nan, 9.0], [-1.0, 0.5, np.inf]], dtype=np.float32)
    rgb = colorize_depth(depth, vmin=1.0, vmax=3.0, cmap="turbo")
    assert rgb.shape == (3, 3, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], mpl_rgb("turbo", 0.0))
    np.testing.assert_array_equal(rgb[0, 1], mpl_rgb("turbo", 1.0))
    np.testing.assert_array_equal(rgb[0, 2], colormap_lut("turbo")[128])  # 0.5 → index round(127.5) = 128
    np.testing.assert_array_equal(rgb[1, 2], rgb[0, 1])  # above vmax: clipped
    np.testing.assert_array_equal(rgb[2, 1], rgb[0, 0])  # below vmin but valid: clipped
    for r, c in ((1, 0), (1, 1), (2, 0), (2, 2)):  # 0, NaN, negative, inf
        np.testing.assert_array_equal(rgb[r, c], [0, 0, 0])
    with pytest.raises(ValueError, match="vmin < vmax"):
        colorize_depth(depth, 2.0, 2.0)
    with pytest.raises(ValueError, match="unknown colour map"):
        colorize_depth(depth, 0.0, 1.0, cmap="no-such-map")


def test_colorize_error_and_abs_error():
    pred = np.array([[1.0, 2.0], [0.0, 4.0]], dtype=np.float32)
    gt = np.array([[1.5, 0.0], [1.0, 3.0]], dtype=np.float32)
    err = abs_depth_error(pred, gt)
    np.testing.assert_allclose(err, [[0.5, np.nan], [np.nan, 1.0]])
    # GT at twice the resolution is nearest-resized to the prediction's grid first
    np.testing.assert_allclose(abs_depth_error(pred, np.kron(gt, np.ones((2, 2), np.float32))), err)
    rgb = colorize_error(err, vmax=1.0, cmap="magma")
    np.testing.assert_array_equal(rgb[0, 0], colormap_lut("magma")[128])
    np.testing.assert_array_equal(rgb[1, 1], mpl_rgb("magma", 1.0))
    np.testing.assert_array_equal(rgb[0, 1], ERROR_INVALID_RGB)


def test_add_colorbar_appends_the_ramp():
    image = np.zeros((40, 200, 3), dtype=np.uint8)
    out = add_colorbar(image, 0.0, 5.0, "depth [m]", cmap="viridis")
    assert out.shape == (40 + colorbar_height(200), 200, 3)
    np.testing.assert_array_equal(out[:40], image)
    ramp_row = out[42]
    lut = colormap_lut("viridis")
    margin = 200 // 40
    np.testing.assert_array_equal(ramp_row[margin], lut[0])
    np.testing.assert_array_equal(ramp_row[200 - margin - 1], lut[255])
    assert (out[-8:] < 128).any()  # tick labels written in black on white


def test_strip_image_layout_with_and_without_ground_truth():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    pred = np.linspace(0.5, 4.5, 48 * 64, dtype=np.float32).reshape(48, 64)
    strip = strip_image(image, pred, pred.copy(), depth_range=(0.0, 5.0), error_max=0.5, title="00003.png")
    h_panel = strip.shape[0]
    assert strip.shape[1] == 4 * 64 + 3 * 2 and strip.dtype == np.uint8
    title_h = h_panel - 48 - colorbar_height(64)
    pred_panel = strip[title_h:title_h + 48, 66:130]
    gt_panel = strip[title_h:title_h + 48, 132:196]
    err_panel = strip[title_h:title_h + 48, 198:262]
    np.testing.assert_array_equal(pred_panel, colorize_depth(pred, 0.0, 5.0))
    np.testing.assert_array_equal(pred_panel, gt_panel)
    assert (err_panel == colormap_lut("magma")[0]).all()  # zero error everywhere
    no_gt = strip_image(image, pred, None)
    assert no_gt.shape == strip.shape
    blank = no_gt[title_h:title_h + 48, 132:262]
    assert (blank == BLANK_RGB).all(axis=2).mean() > 0.8  # blank panels (apart from the "no ground truth" text)


# ----------------------------------------------------------------------------------------------------------------
# mp4


def test_mp4_writer_pads_to_even_and_counts_frames(tmp_path: Path):
    assert pad_to_even(np.zeros((31, 45, 3), np.uint8)).shape == (32, 46, 3)
    frames = [np.full((31, 45, 3), 30 * i, dtype=np.uint8) for i in range(6)]
    path = tmp_path / "v.mp4"
    assert write_mp4(path, frames, fps=5) == 6
    reader = imageio.get_reader(str(path))
    back = [f for f in reader]
    assert reader.get_meta_data()["codec"] == "h264"
    assert len(back) == 6 and back[0].shape == (32, 46, 3)
    means = [float(f[:31, :45].mean()) for f in back]
    np.testing.assert_allclose(means, [30 * i for i in range(6)], atol=4)
    # a frame of the wrong size: error, and no file under the final name
    bad = tmp_path / "bad.mp4"
    with pytest.raises(ValueError, match="but the video is"):
        with Mp4Writer(bad) as writer:
            writer.append(frames[0])
            writer.append(np.zeros((10, 10, 3), np.uint8))
    assert not bad.exists() and not list(tmp_path.glob(".bad*"))


def write_predictions(scene_dir: Path, out: Path, names: list[str], size_wh: tuple[int, int], scale: float) -> None:
    from videomvs.data.scene import load_scene

    scene = load_scene(scene_dir, check_files=False)
    idx = [scene.index_of(n) for n in names]
    w, h = size_wh
    K = scene.K.copy()
    K[0] *= w / scene.image_size[0]
    K[1] *= h / scene.image_size[1]
    if scene.has_depth:
        depth = np.stack([cv2.resize(scene.depth(i), (w, h), interpolation=cv2.INTER_NEAREST) for i in idx])
    else:
        depth = np.full((len(idx), h, w), 2.0, dtype=np.float32)
    save_npz_atomic(out / "predictions.npz", names=np.array(names), depth=(depth * scale).astype(np.float32),
                    K=K, world_T_cam=scene.world_T_cam[idx])


def test_video_command_on_hololens(hololens_dir: Path, tmp_path: Path, capsys):
    names = ["00003.png", "00010.png", "00020.png", "00030.png", "00040.png"]
    pred_dir = tmp_path / "pred"
    write_predictions(hololens_dir, pred_dir, names, (160, 128), scale=1.05)
    assert main(["video", str(pred_dir), str(hololens_dir), "--fps", "5", "--depth-max", "4"]) == 0
    assert "wrote 5 frames" in capsys.readouterr().out
    reader = imageio.get_reader(str(pred_dir / "video.mp4"))
    frames = [f for f in reader]
    assert reader.get_meta_data()["fps"] == 5.0
    expected = strip_image(np.zeros((360, 540, 3), np.uint8), np.ones((128, 160), np.float32))
    assert len(frames) == 5
    assert frames[0].shape == pad_to_even(expected).shape
    for f in frames:
        assert f.std() > 20  # not a constant frame
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 5  # the frames differ
    # the error panel shows 5 % of the depth: brighter than zero error
    title_h = expected.shape[0] - 128 - colorbar_height(160)
    err = frames[0][title_h + 10:title_h + 118, 3 * 162 + 10:3 * 162 + 150].astype(float)
    assert err.mean() > colormap_lut("magma")[0].mean() + 10


def test_video_without_ground_truth_and_errors(scene_factory, tmp_path: Path, capsys):
    scene = scene_factory(n=3, width=40, height=30, depth=False)
    pred_dir = tmp_path / "pred"
    write_predictions(scene, pred_dir, ["00000.png", "00001.png", "00002.png"], (32, 24), scale=1.0)
    out = tmp_path / "out.mp4"
    assert main(["video", str(pred_dir), str(scene), "--out", str(out)]) == 0
    frames = [f for f in imageio.get_reader(str(out))]
    assert len(frames) == 3
    expected = strip_image(np.zeros((30, 40, 3), np.uint8), np.ones((24, 32), np.float32))
    title_h = expected.shape[0] - 24 - colorbar_height(32)
    gt_panel = frames[1][title_h + 2:title_h + 8, 2 * 34 + 2:2 * 34 + 30].astype(float)
    np.testing.assert_allclose(gt_panel.mean(axis=(0, 1)), BLANK_RGB, atol=12)  # blank: no depth
    capsys.readouterr()
    assert main(["video", str(tmp_path / "none"), str(scene)]) == 2
    assert "prediction folder does not exist" in capsys.readouterr().err
    assert main(["video", str(pred_dir), str(scene), "--out", str(tmp_path / "x.avi")]) == 2
    assert "ending in .mp4" in capsys.readouterr().err
    assert main(["video", str(pred_dir), str(scene), "--cmap", "nope"]) == 2
    assert "--cmap" in capsys.readouterr().err
    np.savez(tmp_path / "pred" / "predictions.npz", names=np.array(["99999.png"]), depth=np.ones((1, 4, 4)),
             K=np.eye(3), world_T_cam=np.eye(4)[None])
    assert main(["video", str(pred_dir), str(scene), "--out", str(tmp_path / "y.mp4")]) == 2
    assert "no image named '99999.png'" in capsys.readouterr().err
    assert not (tmp_path / "y.mp4").exists()


def test_default_depth_max():
    assert default_depth_max(np.full((2, 4, 4), 2.2)) == 2.5
    assert default_depth_max(np.full((1, 3, 3), 3.0)) == 3.0
    assert default_depth_max(np.zeros((1, 3, 3))) == 5.0
    assert default_depth_max(np.full((1, 3, 3), 0.1)) == 0.5


# ----------------------------------------------------------------------------------------------------------------
# rerun


def test_rerun_recording_of_three_frames_and_a_mesh(tmp_path: Path):
    import open3d as o3d
    import rerun as rr

    mesh = o3d.geometry.TriangleMesh.create_box(0.5, 0.5, 0.5)
    mesh.compute_vertex_normals()
    mesh.paint_uniform_color([0.2, 0.6, 0.9])
    mesh_path = tmp_path / "box.ply"
    o3d.io.write_triangle_mesh(str(mesh_path), mesh)
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    path = tmp_path / "rec" / "run.rrd"
    with open_recording(path) as rec:
        for i in range(3):
            pose = np.eye(4)
            pose[0, 3] = 0.1 * i
            image = np.full((48, 64, 3), 50 * i, dtype=np.uint8)  # resized to the 32×24 depth
            depth = np.full((24, 32), 1.5 + 0.1 * i, dtype=np.float32)
            log_frame(rec, i, f"{i:05d}.png", image, depth, K, pose, gt_depth_hw=depth * 1.01)
        log_mesh(rec, mesh_path)
        assert not path.exists()  # written under a temporary name until closed
    assert path.is_file() and path.stat().st_size > 1000
    assert len(rec.camera_centres) == 3
    entities = {c.entity_path for c in rr.chunk.RrdReader(path).stream()}
    assert {"/world/camera", "/world/camera/image", "/world/camera/image/rgb", "/world/camera/image/depth",
            "/world/camera/image/gt_depth", "/world/points", "/world/trajectory", "/world/mesh"} <= entities
    assert not list(path.parent.glob(".*tmp*"))
    # an exception inside the block leaves no file
    failed = tmp_path / "failed.rrd"
    with pytest.raises(RuntimeError):
        with open_recording(failed) as rec:
            log_frame(rec, 0, "a.png", image, depth, K, np.eye(4))
            raise RuntimeError("interrupted")
    assert not failed.exists() and not list(tmp_path.glob(".failed*"))


def test_missing_optional_packages_are_clear_user_errors(monkeypatch, tmp_path: Path):
    import sys

    from videomvs.errors import MissingDependencyError

    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(MissingDependencyError, match=r'videomvs\[rerun\]'):
        open_recording(tmp_path / "x.rrd")
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingDependencyError, match=r'videomvs\[viz\]'):
        colormap_lut("cividis")  # not cached yet
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v2", None)
    with pytest.raises(MissingDependencyError, match=r'videomvs\[viz\]'):
        Mp4Writer(tmp_path / "x.mp4")
    assert not list(tmp_path.iterdir())
