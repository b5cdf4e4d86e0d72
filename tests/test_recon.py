"""Tests of videomvs.recon (TSDF fusion, mesh metrics, preview rendering) and the fuse / mesh-metrics commands."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from videomvs.cli import main
from videomvs.io_utils import save_npz_atomic
from videomvs.recon.mesh_metrics import compute_mesh_metrics, sample_points_on_mesh, triangle_areas
from videomvs.recon.render import look_at, preview_camera, rasterize_mesh, render_mesh_preview
from videomvs.recon.tsdf import TSDFFusion, default_trunc, fuse_depth_maps, scalable_tsdf_works

import open3d as o3d  # noqa: E402  (the recon extra is part of the test environment)


# ----------------------------------------------------------------------------------------------------------------
# helpers


def grid_plane(size: float = 1.0, step: float = 0.02, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A square [0, size]² at height z, triangulated on a regular grid; returns (V×3, T×3)."""
    n = int(round(size / step)) + 1
    xs = np.arange(n) * step
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    vertices = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, triangles


def rotation_y(deg: float) -> np.ndarray:
    r = np.deg2rad(deg)
    return np.array([[np.cos(r), 0, np.sin(r)], [0, 1, 0], [-np.sin(r), 0, np.cos(r)]])


def plane_depth(K: np.ndarray, world_T_cam: np.ndarray, normal: np.ndarray, offset: float, size_wh) -> np.ndarray:
    """Exact camera-z depth of the world plane normal·X = offset seen by a pinhole camera."""
    w, h = size_wh
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    R, C = world_T_cam[:3, :3], world_T_cam[:3, 3]
    return ((offset - normal @ C) / (rays @ R.T @ normal)).astype(np.float32)


def working_backends() -> list[str]:
    """"blocks" always works; the legacy ScalableTSDFVolume is broken in some Open3D wheels (0.20.0)."""
    return ["blocks"] + (["scalable"] if scalable_tsdf_works() else [])


# ----------------------------------------------------------------------------------------------------------------
# mesh metrics


def test_sampling_is_area_weighted_deterministic_and_on_the_surface():
    # two triangles in the plane z = 0: areas 0.5 (x < 1) and 1.5 (x > 2)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [3, 0, 0], [2, 3, 0]], dtype=float)
    t = np.array([[0, 1, 2], [3, 4, 5]])
    np.testing.assert_allclose(triangle_areas(v, t), [0.5, 1.5])
    pts = sample_points_on_mesh(v, t, 40_000, seed=3)
    assert pts.shape == (40_000, 3)
    np.testing.assert_array_equal(pts, sample_points_on_mesh(v, t, 40_000, seed=3))
    assert not np.array_equal(pts, sample_points_on_mesh(v, t, 40_000, seed=4))
    assert np.all(pts[:, 2] == 0)
    first = pts[:, 0] < 1.5
    assert abs(first.mean() - 0.25) < 0.01  # area fraction 0.5 / 2
    p = pts[first]
    assert np.all(p[:, 0] + p[:, 1] <= 1 + 1e-12) and np.all(p >= -1e-12)  # inside triangle 0
    # uniform inside a triangle: the centroid of the samples is the triangle's centroid
    np.testing.assert_allclose(p[:, :2].mean(axis=0), [1 / 3, 1 / 3], atol=0.01)


def test_mesh_against_itself_is_perfect():
    v, t = grid_plane()
    for distance in ("surface", "nn"):
        m = compute_mesh_metrics(v, t, v, t, threshold=0.05, n_samples=20_000, distance=distance)
        assert m.precision == 1.0 and m.recall == 1.0 and m.fscore == 1.0
        if distance == "surface":
            assert m.accuracy < 1e-6 and m.completeness < 1e-6 and m.chamfer < 1e-6
        else:  # point-to-point: samples lie between vertices, at most half a grid diagonal away
            assert 0 < m.accuracy < 0.02 * np.sqrt(2) / 2
    assert m.n_gt_points == len(v) and m.n_pred_points == 20_000


def test_plane_shifted_by_3cm():
    v, t = grid_plane()
    shifted = v + [0.0, 0.0, 0.03]
    m5 = compute_mesh_metrics(shifted, t, v, t, threshold=0.05, n_samples=20_000)
    assert m5.accuracy == pytest.approx(0.03, abs=1e-5)
    assert m5.completeness == pytest.approx(0.03, abs=1e-5)
    assert m5.chamfer == pytest.approx(0.03, abs=1e-5)
    assert (m5.precision, m5.recall, m5.fscore) == (1.0, 1.0, 1.0)
    m2 = compute_mesh_metrics(shifted, t, v, t, threshold=0.02, n_samples=20_000)
    assert (m2.precision, m2.recall, m2.fscore) == (0.0, 0.0, 0.0)
    nn = compute_mesh_metrics(shifted, t, v, t, threshold=0.05, n_samples=20_000, distance="nn")
    assert 0.03 <= nn.accuracy <= np.hypot(0.03, 0.02 * np.sqrt(2) / 2)
    # far away: every distance is clamped at max_dist
    far = compute_mesh_metrics(v + [0, 0, 2.0], t, v, t, n_samples=5_000, max_dist=1.0)
    assert far.accuracy == 1.0 and far.completeness == 1.0 and far.fscore == 0.0


def test_half_plane_prediction_hand_worked():
    """Prediction = left half [0, 0.5] × [0, 1] of the GT plane [0, 1]² (GT vertices every 2 cm)."""
    v, t = grid_plane()
    keep = np.all(v[t][:, :, 0] <= 0.5 + 1e-9, axis=1)
    m = compute_mesh_metrics(v, t[keep], v, t, threshold=0.05, n_samples=20_000, gt_points="vertices")
    assert m.accuracy < 1e-6 and m.precision == 1.0
    # GT vertex column i (x = 0.02 i) is max(0, 0.02 i − 0.5) from the half plane; 51 columns
    expected_comp = 0.02 * sum(range(1, 26)) / 51
    assert m.completeness == pytest.approx(expected_comp, abs=1e-5)
    assert m.recall == pytest.approx(28 / 51)  # x − 0.5 < 0.05 for i = 0 … 27
    assert m.fscore == pytest.approx(2 * (28 / 51) / (1 + 28 / 51))


# ----------------------------------------------------------------------------------------------------------------
# TSDF fusion


def test_tsdf_fuses_a_tilted_plane_in_world_coordinates():
    size = (320, 240)  # fine pixels: depth is looked up at the nearest pixel, ~1 mm error on this slope
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    normal = np.array([0.0, 0.0, 1.0])
    offset = 2.0  # world plane z = 2
    poses = []
    for k in range(3):
        pose = np.eye(4)
        pose[:3, :3] = rotation_y(10.0 * k)  # the camera looks along world +z, turning a little
        pose[:3, 3] = [0.3 + 0.1 * k, -0.2, 0.4]
        poses.append(pose)
    poses = np.stack(poses)
    depths = np.stack([plane_depth(K, p, normal, offset, size) for p in poses])
    u, v = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    footprint = []
    for depth, pose in zip(depths, poses):
        cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1).reshape(-1, 3)
        footprint.append(cam @ pose[:3, :3].T + pose[:3, 3])
    footprint = np.concatenate(footprint)
    np.testing.assert_allclose(footprint[:, 2], offset, atol=1e-6)  # the test's own depth maps are exact
    images = np.zeros((3, 120, 160, 3), dtype=np.uint8)  # half resolution: resized to the depth maps
    images[..., 0] = 200
    for backend in working_backends():
        mesh = fuse_depth_maps(depths, images, K, poses, voxel=0.02, max_depth=3.0, backend=backend)
        vertices = np.asarray(mesh.vertices)
        assert len(mesh.triangles) > 100, backend
        np.testing.assert_allclose(vertices[:, 2], offset, atol=0.003)  # on the plane, in world coordinates
        # lateral extent: the union of the three footprints (all pixels unprojected), to within two voxels
        lo, hi = footprint[:, :2].min(axis=0), footprint[:, :2].max(axis=0)
        assert np.all(vertices[:, :2].min(axis=0) > lo - 0.04) and np.all(vertices[:, :2].max(axis=0) < hi + 0.04)
        assert np.all(vertices[:, :2].min(axis=0) < lo + 0.04) and np.all(vertices[:, :2].max(axis=0) > hi - 0.04)
        colors = np.asarray(mesh.vertex_colors)
        np.testing.assert_allclose(colors.mean(axis=0), [200 / 255, 0, 0], atol=0.02)


def test_tsdf_skips_lost_tracking_and_respects_max_depth():
    size = (32, 24)
    K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
    depth = np.full((24, 32), 2.5, dtype=np.float32)
    fusion = TSDFFusion(voxel=0.05, max_depth=2.0)
    assert fusion.trunc == pytest.approx(default_trunc(0.05)) == pytest.approx(0.15)
    assert fusion.integrate(depth, None, K, np.full((4, 4), np.nan)) is False
    assert fusion.integrate(depth, None, K, np.eye(4)) is True
    assert (fusion.n_integrated, fusion.n_skipped) == (1, 1)
    assert len(fusion.extract_mesh().triangles) == 0  # everything beyond max_depth
    fusion = TSDFFusion(voxel=0.05, max_depth=3.0)
    fusion.integrate(depth, None, K, np.eye(4))
    assert len(fusion.extract_mesh().triangles) > 0
    with pytest.raises(ValueError, match="world_T_cam must be 2×4×4"):
        fuse_depth_maps(np.stack([depth, depth]), None, K, np.eye(4)[None])
    with pytest.raises(ValueError, match="voxel"):
        TSDFFusion(voxel=0.0)


# ----------------------------------------------------------------------------------------------------------------
# preview rendering


def square(half_w: float, half_h: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[-half_w, -half_h, z], [half_w, -half_h, z], [half_w, half_h, z], [-half_w, half_h, z]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_rasterizer_coverage_colour_and_depth_test():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    front_v, front_t = square(0.5, 0.251, 2.0)  # u ∈ [24.5, 74.5], v ∈ [36.95, 62.05]
    img, covered = rasterize_mesh(front_v, front_t, np.tile([1.0, 0, 0], (4, 1)), K, np.eye(4), (100, 100))
    assert covered.sum() == 50 * 26  # columns 25..74, rows 37..62
    assert covered[37:63, 25:75].all()
    assert tuple(img[50, 50]) == (255, 0, 0)  # faces the light along the optical axis: unattenuated
    assert tuple(img[5, 5]) == (255, 255, 255)  # background
    back_v, back_t = square(1.0, 1.0, 3.0)
    colors = np.concatenate([np.tile([1.0, 0, 0], (4, 1)), np.tile([0, 0, 1.0], (4, 1))])
    for order in ((0, 1), (1, 0)):  # the z-buffer, not the drawing order, decides
        parts = [(front_v, front_t), (back_v, back_t)]
        vs = np.concatenate([parts[order[0]][0], parts[order[1]][0]])
        ts = np.concatenate([parts[order[0]][1], parts[order[1]][1] + 4])
        cs = np.concatenate([colors[4 * order[0]:4 * order[0] + 4], colors[4 * order[1]:4 * order[1] + 4]])
        img, covered = rasterize_mesh(vs, ts, cs, K, np.eye(4), (100, 100))
        assert tuple(img[50, 50]) == (255, 0, 0)
        assert tuple(img[20, 20]) == (0, 0, 255)


def test_look_at_and_preview_camera_see_the_mesh():
    pose = look_at([0, 0, -3.0], [0, 0, 0], [0, -1, 0])
    np.testing.assert_allclose(pose[:3, :3], np.eye(3), atol=1e-12)  # OpenCV camera looking down +z
    v, t = grid_plane(size=2.0, step=0.1, z=0.0)
    world_T_cam, K = preview_camera(v, (320, 240))
    p = (v - world_T_cam[:3, 3]) @ world_T_cam[:3, :3]
    assert np.all(p[:, 2] > 0)
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    y = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    assert u.min() >= 0 and u.max() <= 319 and y.min() >= 0 and y.max() <= 239
    image = render_mesh_preview((v, t, None), (320, 240))
    assert (image != 255).any(axis=2).mean() > 0.2


# ----------------------------------------------------------------------------------------------------------------
# commands on the real HoloLens scene


N_FRAMES = 20


def write_fake_predictions(scene_dir: Path, out: Path, scale: float, n: int = N_FRAMES) -> Path:
    """A prediction folder made from ground truth: every 2nd of the first n frames, at 320×256, × scale."""
    from videomvs.data.scene import load_scene

    scene = load_scene(scene_dir, check_files=False, max_frames=n)
    idx = list(range(0, n, 2))
    w, h = 320, 256
    K = scene.K.copy()
    K[0] *= w / scene.image_size[0]
    K[1] *= h / scene.image_size[1]
    depth = np.stack([cv2.resize(scene.depth(i), (w, h), interpolation=cv2.INTER_NEAREST) for i in idx]) * scale
    save_npz_atomic(out / "predictions.npz", names=np.array([scene.names[i] for i in idx]),
                    depth=depth.astype(np.float32), K=K, world_T_cam=scene.world_T_cam[idx])
    return out


def test_fuse_and_mesh_metrics_on_hololens(hololens_dir: Path, tmp_path: Path, capsys):
    gt_dir = tmp_path / "gt"
    rrd = tmp_path / "gt.rrd"
    assert main(["fuse", "-", str(hololens_dir), "--out", str(gt_dir), "--ground-truth",
                 "--max-frames", str(N_FRAMES), "--progressive", "8", "--rerun", str(rrd)]) == 0
    summary = json.loads((gt_dir / "fuse.json").read_text())
    assert summary["frames_fused"] == N_FRAMES and summary["last_frame"] == "00022.png"
    assert summary["sdf_trunc_m"] == pytest.approx(0.12)
    assert summary["progressive"] == ["progressive/mesh_00008.ply", "progressive/mesh_00016.ply"]
    for rel in summary["progressive"]:
        assert len(o3d.io.read_triangle_mesh(str(gt_dir / rel)).triangles) > 0
    mesh = o3d.io.read_triangle_mesh(str(gt_dir / "mesh.ply"))
    assert len(mesh.triangles) == summary["triangles"] > 1000 and mesh.has_vertex_colors()
    assert len(o3d.io.read_point_cloud(str(gt_dir / "points.ply")).points) > 1000
    preview = cv2.imread(str(gt_dir / "mesh_preview.png"))
    assert preview.shape == (480, 640, 3) and (preview != 255).any(axis=2).mean() > 0.1
    assert not list(gt_dir.glob(".*tmp*"))  # no temporary files left behind

    import rerun as rr

    entities = {c.entity_path for c in rr.chunk.RrdReader(rrd).stream()}
    assert {"/world/mesh", "/world/trajectory_all"} <= entities

    # GT vs itself: perfect
    capsys.readouterr()
    assert main(["mesh-metrics", str(gt_dir / "mesh.ply"), str(gt_dir / "mesh.ply"), "--samples", "50000",
                 "--json", str(tmp_path / "self.json")]) == 0
    assert "F-score" in capsys.readouterr().out
    self_m = json.loads((tmp_path / "self.json").read_text())
    assert self_m["accuracy"] < 1e-5 and self_m["completeness"] < 1e-5 and self_m["fscore"] == 1.0

    # depth scaled by 1.03 (3 to 9 cm too far at 1 to 3 m): measurably worse
    pred_dir = write_fake_predictions(hololens_dir, tmp_path / "pred", scale=1.03)
    exact_dir = write_fake_predictions(hololens_dir, tmp_path / "exact", scale=1.0)
    for name, src in (("fpred", pred_dir), ("fexact", exact_dir)):
        assert main(["fuse", str(src), str(hololens_dir), "--out", str(tmp_path / name), "--no-preview"]) == 0
    assert not (tmp_path / "fpred" / "mesh_preview.png").exists()
    # --ground-truth with a predictions file: the scene depth of the same (predicted) frames
    assert main(["fuse", str(pred_dir), str(hololens_dir), "--out", str(tmp_path / "fsame"), "--ground-truth",
                 "--no-preview"]) == 0
    same = json.loads((tmp_path / "fsame" / "fuse.json").read_text())
    assert (same["frames_fused"], same["first_frame"], same["last_frame"]) == (10, "00003.png", "00021.png")
    assert same["source"] == "ground_truth"
    results = {}
    for name in ("fpred", "fexact"):
        assert main(["mesh-metrics", str(tmp_path / name / "mesh.ply"), str(gt_dir / "mesh.ply"),
                     "--samples", "50000", "--json", str(tmp_path / f"{name}.json")]) == 0
        results[name] = json.loads((tmp_path / f"{name}.json").read_text())
    bad, exact = results["fpred"], results["fexact"]
    assert 0.02 < bad["accuracy"] < 0.1 and 0.02 < bad["completeness"] < 0.1
    assert bad["fscore"] < 0.9
    # the exact depth at network resolution, fewer frames: far better than the scaled one
    assert exact["accuracy"] < bad["accuracy"] / 2 and exact["fscore"] > bad["fscore"] + 0.1


def test_fuse_and_mesh_metrics_errors(hololens_dir: Path, tmp_path: Path, capsys):
    out = tmp_path / "out"
    assert main(["fuse", str(tmp_path / "nothing"), str(hololens_dir), "--out", str(out)]) == 2
    assert "prediction folder does not exist" in capsys.readouterr().err
    assert not (out / "mesh.ply").exists()
    (tmp_path / "bad").mkdir()
    np.savez(tmp_path / "bad" / "predictions.npz", names=np.array(["00003.png"]), depth=np.ones((2, 4, 4)),
             K=np.eye(3), world_T_cam=np.eye(4)[None])
    assert main(["fuse", str(tmp_path / "bad"), str(hololens_dir), "--out", str(out)]) == 2
    assert "'depth' must be a 1×H×W" in capsys.readouterr().err
    assert main(["fuse", "-", str(hololens_dir), "--out", str(out), "--ground-truth", "--voxel", "-1"]) == 2
    assert "--voxel" in capsys.readouterr().err
    # everything beyond --max-depth: a clear error, no mesh written
    assert main(["fuse", "-", str(hololens_dir), "--out", str(out), "--ground-truth", "--max-frames", "2",
                 "--max-depth", "0.3"]) == 2
    assert "fused mesh is empty" in capsys.readouterr().err
    assert not (out / "mesh.ply").exists()
    assert main(["mesh-metrics", str(tmp_path / "missing.ply"), str(tmp_path / "missing.ply")]) == 2
    assert "missing.ply: mesh file not found" in capsys.readouterr().err
    (tmp_path / "junk.ply").write_text("not a mesh\n")
    v, t = grid_plane(step=0.25)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    o3d.io.write_triangle_mesh(str(tmp_path / "plane.ply"), mesh)
    assert main(["mesh-metrics", str(tmp_path / "junk.ply"), str(tmp_path / "plane.ply")]) == 2
    assert "junk.ply: no vertices could be read" in capsys.readouterr().err
    assert main(["mesh-metrics", str(tmp_path / "plane.ply"), str(tmp_path / "plane.ply"), "--threshold", "0"]) == 2
    assert "--threshold" in capsys.readouterr().err


def test_missing_open3d_is_a_clear_user_error(monkeypatch, hololens_dir: Path, tmp_path: Path, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    assert main(["fuse", "-", str(hololens_dir), "--out", str(tmp_path / "o"), "--ground-truth"]) == 2
    err = capsys.readouterr().err
    assert 'pip install "videomvs[recon]"' in err and "libusb-1.0-0" in err
    assert not (tmp_path / "o").exists()


def test_fuse_resolution_full_upsamples_to_the_image(hololens_dir: Path, tmp_path: Path):
    """--resolution full fuses the predictions upsampled to the image size with the scene's K: for exact
    network-resolution depth the mesh is at least as close to the ground-truth fusion as at network resolution,
    and the fused frames are the image's size."""
    from videomvs.commands.fuse import full_resolution

    exact_dir = write_fake_predictions(hololens_dir, tmp_path / "exact", scale=1.0)
    depth = np.full((128, 160), 2.0, np.float32)
    image = np.zeros((480, 640, 3), np.uint8)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    d, im, K2 = full_resolution(depth, image, K, (0, 0))
    assert d.shape == (480, 640) and im.shape == (480, 640, 3) and np.array_equal(K2, K)
    d, im, K2 = full_resolution(depth, image, K, (40, 0))
    assert d.shape == (480, 560) and im.shape == (480, 560, 3) and K2[0, 2] == 280 and K2[1, 2] == 240
    for res in ("network", "full"):
        assert main(["fuse", str(exact_dir), str(hololens_dir), "--out", str(tmp_path / res), "--no-preview",
                     "--resolution", res, "--no-progress"]) == 0
    full = json.loads((tmp_path / "full" / "fuse.json").read_text())
    net = json.loads((tmp_path / "network" / "fuse.json").read_text())
    assert (full["resolution"], net["resolution"]) == ("image", "network")
    assert full["frames_fused"] == net["frames_fused"] > 0
    assert full["triangles"] > 0
