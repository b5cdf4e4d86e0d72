"""Hand-worked convention cases for videomvs.geometry (see docs/conventions.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from videomvs import geometry as g

DTYPES = [torch.float32, torch.float64]
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _K(fx=100.0, fy=110.0, cx=39.5, cy=29.5, dtype=torch.float64, device="cpu"):
    return torch.tensor([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=dtype, device=device)[None]


def _pose(R=None, t=(0.0, 0.0, 0.0), dtype=torch.float64):
    T = torch.eye(4, dtype=dtype)
    if R is not None:
        T[:3, :3] = torch.as_tensor(R, dtype=dtype)
    T[:3, 3] = torch.as_tensor(t, dtype=dtype)
    return T[None]


def _rot_z(theta):
    c, s = math.cos(theta), math.sin(theta)
    return [[c, -s, 0], [s, c, 0], [0, 0, 1]]


def _rot_y(theta):
    c, s = math.cos(theta), math.sin(theta)
    return [[c, 0, s], [0, 1, 0], [-s, 0, c]]


# ---------------------------------------------------------------- poses
@pytest.mark.parametrize("dtype", DTYPES)
def test_pose_distance_translation_only(dtype):
    a = _pose(dtype=dtype)
    b = _pose(t=(0.3, 0.4, 0.0), dtype=dtype)
    combined, R_m, t_m = g.pose_distance(a, b)
    assert t_m.item() == pytest.approx(0.5, abs=1e-6)
    assert R_m.item() == pytest.approx(0.0, abs=1e-6)
    assert combined.item() == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("theta_deg", [10.0, 90.0, 180.0])
def test_pose_distance_rotation(theta_deg):
    theta = math.radians(theta_deg)
    a = _pose(R=_rot_y(0.3), t=(1.0, 2.0, 3.0))
    # rotate b relative to a by theta about a's z axis, same centre
    b = a.clone()
    b[0, :3, :3] = a[0, :3, :3] @ torch.tensor(_rot_z(theta), dtype=torch.float64)
    combined, R_m, t_m = g.pose_distance(a, b)
    # tr R = 1 + 2 cos θ  ⇒  R_measure = sqrt(2/3 · (2 − 2 cos θ))
    expected = math.sqrt(2.0 / 3.0 * (2.0 - 2.0 * math.cos(theta)))
    assert R_m.item() == pytest.approx(expected, rel=1e-9)
    assert t_m.item() == pytest.approx(0.0, abs=1e-9)
    assert combined.item() == pytest.approx(expected, rel=1e-9)


def test_pose_distance_trace_clamped_no_nan():
    # rounding can make tr R slightly above 3; the official clamp keeps the measure finite (0)
    a = _pose()
    b = _pose()
    b[0, 0, 0] = 1.0 + 1e-7
    _, R_m, _ = g.pose_distance(a, b)
    assert torch.isfinite(R_m).all() and R_m.item() == 0.0


def test_relative_pose_maps_points_between_cameras():
    world_T_a = _pose(R=_rot_y(0.4), t=(1.0, 0.0, 0.5))
    world_T_b = _pose(R=_rot_z(-0.2), t=(0.0, 2.0, 0.0))
    a_T_b = g.relative_pose(world_T_a, world_T_b)
    p_b = torch.tensor([0.3, -0.2, 2.0, 1.0], dtype=torch.float64)
    p_world = world_T_b[0] @ p_b
    np.testing.assert_allclose((a_T_b[0] @ p_b).numpy(), (torch.inverse(world_T_a[0]) @ p_world).numpy(), atol=1e-12)


# ---------------------------------------------------------------- planes
def test_depth_planes_uniform_in_inverse_depth():
    d = g.depth_planes(64, 0.25, 20.0, dtype=torch.float64)
    assert d.shape == (64,)
    assert d[0].item() == pytest.approx(20.0) and d[-1].item() == pytest.approx(0.25)
    inv = 1.0 / d
    steps = inv[1:] - inv[:-1]
    np.testing.assert_allclose(steps.numpy(), (4.0 - 0.05) / 63, rtol=1e-9)
    with pytest.raises(ValueError):
        g.depth_planes(1)
    with pytest.raises(ValueError):
        g.depth_planes(8, 2.0, 1.0)


# ---------------------------------------------------------------- camera
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("device", DEVICES)
def test_project_unproject_round_trip(dtype, device):
    torch.manual_seed(0)
    K = _K(dtype=dtype, device=device)
    depth = torch.rand(1, 1, 6, 8, dtype=dtype, device=device) * 5 + 0.5
    points = g.backproject_depth(depth, K)  # 1,3,6,8
    assert points.dtype == dtype
    np.testing.assert_allclose(points[:, 2].cpu().numpy(), depth[:, 0].cpu().numpy(), rtol=1e-6)
    pix = g.project_points(points.permute(0, 2, 3, 1), K[:, None, None])
    grid = g.pixel_grid(6, 8, dtype=dtype, device=device)
    # float64: the kornia/official homogeneous division by (w + 1e-8) leaves a 1e-8 relative scale
    tol = 1e-4 if dtype == torch.float32 else 1e-6
    np.testing.assert_allclose(pix.cpu().numpy(), grid.expand_as(pix).cpu().numpy(), atol=tol)


def test_backproject_hand_worked_pixel():
    K = _K(fx=100.0, fy=200.0, cx=2.0, cy=1.0)
    depth = torch.full((1, 1, 3, 5), 2.0, dtype=torch.float64)
    points = g.backproject_depth(depth, K)
    # pixel (row 2, col 4): u = 4, v = 2 → x = (4 − 2)/100·2 = 0.04, y = (2 − 1)/200·2 = 0.01
    np.testing.assert_allclose(points[0, :, 2, 4].numpy(), [0.04, 0.01, 2.0], atol=1e-15)


def test_transform_points_and_homogeneous_guard():
    T = _pose(R=_rot_z(math.pi / 2), t=(1.0, 0.0, 0.0))
    pts = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 2.0, 3.0]]], dtype=torch.float64)
    out = g.transform_points(T, pts)
    np.testing.assert_allclose(out[0].numpy(), [[1.0, 1.0, 0.0], [-1.0, 0.0, 3.0]], atol=1e-7)
    # |z| ≤ 1e-8 → divided by 1 (kornia / official guard)
    h = torch.tensor([[2.0, 3.0, 0.0], [2.0, 4.0, 2.0]], dtype=torch.float64)
    np.testing.assert_allclose(g.convert_points_from_homogeneous(h).numpy(), [[2.0, 3.0], [1.0, 2.0]], rtol=1e-7)


def test_normalize_pixel_coordinates_corners():
    pix = torch.tensor([[0.0, 0.0], [9.0, 7.0], [4.5, 3.5]], dtype=torch.float64)
    out = g.normalize_pixel_coordinates(pix, height=8, width=10)
    np.testing.assert_allclose(out.numpy(), [[-1, -1], [1, 1], [0, 0]], atol=1e-12)


def test_scale_intrinsics():
    K = _K(fx=100.0, fy=200.0, cx=50.0, cy=40.0)
    K2 = g.scale_intrinsics(K, 0.5, 0.25)
    np.testing.assert_allclose(K2[0].numpy(), [[50, 0, 25], [0, 50, 10], [0, 0, 1]])


# ---------------------------------------------------------------- plane sweep
@pytest.mark.parametrize("dtype", DTYPES)
def test_identity_pose_is_identity_warp(dtype):
    torch.manual_seed(1)
    H, W = 6, 8
    K = _K(dtype=dtype)
    T = _pose(dtype=dtype)
    depths = g.depth_planes(4, 0.5, 10.0, dtype=dtype)
    grid = g.plane_sweep_grid(T, T, K, depths, H, W, official_grid=False)
    expected = g.normalize_pixel_coordinates(g.pixel_grid(H, W, dtype=dtype), H, W)
    for i in range(4):
        np.testing.assert_allclose(grid[0, i].numpy(), expected[0].numpy(), atol=1e-5)
    feats = torch.randn(1, 5, H, W, dtype=dtype)
    cost = g.plane_sweep_cost(feats, feats, T, T, K, depths, official_grid=False)
    np.testing.assert_allclose(cost[0, 2].numpy(), (feats[0] ** 2).mean(0).numpy(), atol=1e-5)


def test_fronto_parallel_plane_disparity():
    # source camera translated by b along +x: a point at depth d seen at u in the reference is at u − fx·b/d
    H, W, fx, b = 6, 40, 100.0, 0.1
    K = _K(fx=fx, fy=fx, cx=19.5, cy=2.5)
    ref = _pose()
    src = _pose(t=(b, 0.0, 0.0))
    depths = torch.tensor([1.0, 2.0, 5.0], dtype=torch.float64)
    grid = g.plane_sweep_grid(ref, src, K, depths, H, W, official_grid=False)
    u = torch.arange(W, dtype=torch.float64)
    for i, d in enumerate(depths.tolist()):
        u_src = (grid[0, i, 3, :, 0] + 1) * (W - 1) / 2
        np.testing.assert_allclose(u_src.numpy(), (u - fx * b / d).numpy(), atol=1e-9)
        v_src = (grid[0, i, 3, :, 1] + 1) * (H - 1) / 2
        np.testing.assert_allclose(v_src.numpy(), 3.0, atol=1e-9)


def test_plane_sweep_homography_by_hand():
    # general pose: q ∝ K (R K⁻¹ p + t/d) with [R|t] = src_T_ref, checked against numpy for one pixel
    K = _K(fx=120.0, fy=115.0, cx=15.5, cy=11.5)
    world_T_ref = _pose(R=_rot_y(0.1), t=(0.2, -0.1, 0.3))
    world_T_src = _pose(R=_rot_z(0.05) @ np.array(_rot_y(0.15)), t=(0.35, -0.05, 0.25))
    d = 2.5
    grid = g.plane_sweep_grid(world_T_ref, world_T_src, K, torch.tensor([d], dtype=torch.float64), 24, 32,
                              official_grid=True)
    src_T_ref = np.linalg.inv(world_T_src[0].numpy()) @ world_T_ref[0].numpy()
    Kn = K[0].numpy()
    p = np.array([7.0, 5.0, 1.0])  # pixel u = 7, v = 5
    X_ref = d * np.linalg.inv(Kn) @ p
    X_src = src_T_ref[:3, :3] @ X_ref + src_T_ref[:3, 3]
    q = Kn @ X_src
    u, v = q[0] / q[2], q[1] / q[2]
    # official normalisation (x − W/2)/(W/2)
    np.testing.assert_allclose(grid[0, 0, 5, 7].numpy(), [(u - 16) / 16, (v - 12) / 12], atol=1e-9)


def test_official_grid_quirk_samples_at_x_times_w_minus_1_over_w():
    H, W = 4, 10
    K = _K(cx=4.5, cy=1.5)
    T = _pose()
    ramp = torch.arange(W, dtype=torch.float64).view(1, 1, 1, W).expand(1, 1, H, W).contiguous()
    ones = torch.ones_like(ramp)
    cost = g.plane_sweep_cost(ones, ramp, T, T, K, torch.tensor([3.0], dtype=torch.float64), official_grid=True)
    x = torch.arange(W, dtype=torch.float64)
    np.testing.assert_allclose(cost[0, 0, 2].numpy(), (x * (W - 1) / W).numpy(), atol=1e-9)
    exact = g.plane_sweep_cost(ones, ramp, T, T, K, torch.tensor([3.0], dtype=torch.float64), official_grid=False)
    np.testing.assert_allclose(exact[0, 0, 2].numpy(), x.numpy(), atol=1e-9)


def test_cost_volume_averages_frames_and_zero_outside():
    torch.manual_seed(2)
    H, W = 6, 8
    K = _K()
    ref = _pose()
    f = torch.randn(1, 4, H, W, dtype=torch.float64)
    src_far = _pose(t=(100.0, 0.0, 0.0))  # everything projects outside → zeros padding
    depths = torch.tensor([1.0, 2.0], dtype=torch.float64)
    outside = g.cost_volume(f, [f], ref, [src_far], K, depths)
    assert torch.count_nonzero(outside) == 0
    same = g.cost_volume(f, [f], ref, [ref], K, depths, official_grid=False)
    mixed = g.cost_volume(f, [f, f], ref, [ref, src_far], K, depths, official_grid=False)
    np.testing.assert_allclose(mixed.numpy(), same.numpy() / 2, atol=1e-12)
    with pytest.raises(ValueError):
        g.cost_volume(f, [], ref, [], K, depths)


# ---------------------------------------------------------------- z-buffer and inverse warp
@pytest.mark.parametrize("dtype", DTYPES)
def test_zbuffer_collisions_farthest_default_nearest_option(dtype):
    # Two source pixels (u = 0, depth 1) and (u = 1, depth 2) land in the same destination pixel when the
    # destination focal length is tiny: u_dst = 0.1 · x/z + 0.
    depth = torch.tensor([[[[1.0, 2.0]]]], dtype=dtype)
    K_src = _K(fx=1.0, fy=1.0, cx=0.0, cy=0.0, dtype=dtype)
    K_dst = _K(fx=0.1, fy=0.1, cx=0.0, cy=0.0, dtype=dtype)
    T = _pose(dtype=dtype)
    far = g.project_depth_zbuffer(depth, K_src, K_dst, T, 1, 2)
    near = g.project_depth_zbuffer(depth, K_src, K_dst, T, 1, 2, keep="nearest")
    assert far.shape == (1, 1, 1, 2)
    # (float64 keeps the official 1/(1 + 1e-8) homogeneous scale, hence approx)
    assert far[0, 0, 0].tolist() == pytest.approx([2.0, 0.0], rel=1e-7)
    assert near[0, 0, 0].tolist() == pytest.approx([1.0, 0.0], rel=1e-7)


def test_zbuffer_translation_moves_depth_and_drops_outside():
    # fronto-parallel wall at 2 m, destination camera 0.5 m closer: depth 1.5 everywhere it is seen
    H, W = 8, 10
    K = _K(fx=10.0, fy=10.0, cx=4.5, cy=3.5)
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    world_T_src = _pose()
    world_T_dst = _pose(t=(0.0, 0.0, 0.5))
    dst_T_src = g.relative_pose(world_T_dst, world_T_src)
    out = g.project_depth_zbuffer(depth, K, K, dst_T_src, H, W)
    hit = out > 0
    assert hit.any()
    np.testing.assert_allclose(out[hit].numpy(), 1.5, rtol=1e-7)
    # the wall is magnified by 2/1.5: 10 source columns spread over ~13 destination columns, so holes remain
    assert hit[0, 0].sum() < H * W


def test_zbuffer_nearest_rounds_half_to_even():
    # a point projecting exactly at u = 0.5 rounds to pixel 0 (torch.round: halves to even)
    depth = torch.tensor([[[[1.0]]]], dtype=torch.float64)
    K_src = _K(fx=1.0, fy=1.0, cx=0.0, cy=0.0)
    K_dst = _K(fx=1.0, fy=1.0, cx=0.5, cy=0.0)
    out = g.project_depth_zbuffer(depth, K_src, K_dst, _pose(), 1, 2)
    assert out[0, 0, 0].tolist() == pytest.approx([1.0, 0.0], rel=1e-7)


def test_downsample_nearest_takes_every_16th_pixel():
    x = torch.arange(32 * 48, dtype=torch.float64).view(1, 1, 32, 48)
    y = g.downsample_nearest(x, 16)
    assert y.shape == (1, 1, 2, 3)
    np.testing.assert_array_equal(y[0, 0].numpy(), x[0, 0, ::16, ::16].numpy())


@pytest.mark.parametrize("dtype", DTYPES)
def test_inverse_warp_identity_and_mask(dtype):
    torch.manual_seed(3)
    H, W = 6, 8
    K = _K(dtype=dtype)
    img = torch.randn(1, 3, H, W, dtype=dtype)
    depth = torch.full((1, 1, H, W), 2.0, dtype=dtype)
    depth[0, 0, 1, 2] = 0.005  # invalid → zeroed
    out = g.inverse_warp(img, depth, _pose(dtype=dtype), K)
    valid = depth[0, 0] > 0.01
    tol = 1e-4 if dtype == torch.float32 else 1e-5
    np.testing.assert_allclose(out[0][:, valid].numpy(), img[0][:, valid].numpy(), atol=tol)
    assert torch.all(out[0, :, 1, 2] == 0)


def test_inverse_warp_translation_shifts_by_disparity():
    # destination camera at the origin, source 0.2 m to the right; wall at 2 m ⇒ shift fx·b/d = 10·0.2/2 = 1 px
    H, W = 4, 12
    K = _K(fx=10.0, fy=10.0, cx=5.5, cy=1.5)
    ramp = torch.arange(W, dtype=torch.float64).view(1, 1, 1, W).expand(1, 1, H, W).contiguous()
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    src_T_dst = g.relative_pose(_pose(t=(0.2, 0.0, 0.0)), _pose())
    out = g.inverse_warp(ramp, depth, src_T_dst, K)
    np.testing.assert_allclose(out[0, 0, 1, 1:].numpy(), np.arange(W - 1, dtype=np.float64), atol=1e-6)
    assert out[0, 0, 1, 0] == 0.0  # samples at u = −1: outside


# ---------------------------------------------------------------- boundaries
def test_shape_and_dtype_errors():
    K = _K()
    with pytest.raises(ValueError, match="depth_b1hw"):
        g.backproject_depth(torch.ones(1, 2, 3, 3, dtype=torch.float64), K)
    with pytest.raises(TypeError, match="dtype"):
        g.backproject_depth(torch.ones(1, 1, 3, 3, dtype=torch.float32), K)
    with pytest.raises(TypeError, match="floating"):
        g.pose_distance(torch.eye(4, dtype=torch.int64), torch.eye(4, dtype=torch.int64))
    with pytest.raises(TypeError, match="torch.Tensor"):
        g.pose_distance(np.eye(4), np.eye(4))
    with pytest.raises(ValueError, match="world_T_a"):
        g.pose_distance(torch.eye(3), torch.eye(3))
    with pytest.raises(ValueError, match="keep"):
        g.project_depth_zbuffer(torch.ones(1, 1, 2, 2, dtype=torch.float64), K, K, _pose(), 2, 2, keep="middle")
    with pytest.raises(ValueError, match="src_features_bchw"):
        g.plane_sweep_cost(torch.ones(1, 2, 3, 3, dtype=torch.float64), torch.ones(1, 2, 3, 4, dtype=torch.float64),
                           _pose(), _pose(), K, torch.tensor([1.0], dtype=torch.float64))


def test_geometry_imports_nothing_else_from_the_package():
    import ast
    from pathlib import Path

    root = Path(g.__file__).parent
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("videomvs"):
                assert node.module.startswith("videomvs.geometry"), f"{path.name} imports {node.module}"
            if isinstance(node, ast.Import):
                for alias in node.names:
                    assert not alias.name.startswith("videomvs") or alias.name.startswith("videomvs.geometry")
