"""The synthetic world: exact depth of hand-made scenes, multi-view consistency, trajectory, layout on disk."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from videomvs.cli import main as cli_main
from videomvs.errors import ConfigError
from videomvs.geometry import inverse_warp
from videomvs.synthetic import (
    Box,
    Cylinder,
    DirectionalLight,
    Material,
    PointLight,
    Quad,
    Renderer,
    Room,
    SceneGeometry,
    Sphere,
    SyntheticConfig,
    SyntheticScene,
    intrinsics_from_fov,
    look_rotation,
    write_scene,
)
from videomvs.synthetic.intrinsics import HFOV_RANGE_DEG, horizontal_fov_deg
from videomvs.synthetic.textures import make_texture, mipmaps
from videomvs.synthetic.trajectory import PATH_CLEARANCE

W, H = 64, 48
K_TEST = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])  # principal point on pixel (24, 32)


def _textures(n: int = 3, size: int = 16) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [make_texture(rng, size) for _ in range(n)]


def _room(size=(4.0, 4.0, 3.0)) -> Room:
    return Room(size, (Material(0, 0.01),) * 6)


def _pose(yaw: float, pitch: float, centre, roll: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = look_rotation(yaw, pitch, roll)
    T[:3, 3] = centre
    return T


def _render(objects, pose, K=K_TEST, room=None):
    geometry = SceneGeometry(room or _room(), list(objects), [PointLight((2.0, 2.0, 2.8), 1.0),
                             DirectionalLight((0.0, -0.6, 0.8), 0.4)], (0.3, 0.3, 0.3), _textures())
    out = Renderer(geometry, K, W, H).render(pose)
    return out.depth_hw.numpy().astype(np.float64), out.primitive_hw.numpy(), out.image_hw3.numpy()


def _rays_world(pose: np.ndarray, K=K_TEST) -> np.ndarray:
    """(H, W, 3) float64 world ray directions with camera z = 1."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    return cam @ pose[:3, :3].T


# --------------------------------------------------------------------------------------------------------------
# exact depth of hand-made scenes


def test_look_rotation_is_opencv_camera():
    R = look_rotation(math.pi / 2, 0.0)  # looking along world +y, z up
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)  # right
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # down = −up
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_fronto_parallel_wall_is_two_metres_everywhere():
    # camera at y = 2 looking along +y at the wall y = 4; the 4 m wide, 3 m high wall fills the view
    depth, prim, image = _render([], _pose(math.pi / 2, 0.0, (2.0, 2.0, 1.5)))
    np.testing.assert_allclose(depth, 2.0, rtol=0, atol=1e-6)
    assert (prim == 0).all()
    assert image.shape == (H, W, 3) and np.isfinite(image).all() and image.min() >= 0


def test_depth_is_camera_z_not_ray_length_when_rotated():
    # rolled and pitched camera looking at the floor z = 0 from 1.5 m: depth = 1.5 / (n · forward-ray) per pixel
    pose = _pose(0.3, -math.radians(70), (2.0, 2.0, 1.5), roll=0.2)
    depth, prim, _ = _render([], pose)
    rays = _rays_world(pose)
    floor = prim == 0
    t_floor = 1.5 / -rays[..., 2]
    hit_floor = floor & (rays[..., 2] < 0)
    x, y = 2.0 + t_floor * rays[..., 0], 2.0 + t_floor * rays[..., 1]
    inside = hit_floor & (x > 0.01) & (x < 3.99) & (y > 0.01) & (y < 3.99)
    assert inside.mean() > 0.5
    np.testing.assert_allclose(depth[inside], t_floor[inside], rtol=2e-6)


def test_sphere_depth_matches_ray_sphere_formula():
    centre, r = np.array([2.0, 3.2, 1.5]), 0.3
    pose = _pose(math.pi / 2, 0.0, (2.0, 2.0, 1.5))
    depth, prim, _ = _render([Sphere(tuple(centre), r, Material(1, 0.01))], pose)
    assert depth[24, 32] == pytest.approx(1.2 - r, abs=1e-6)  # centre pixel: D − r
    rays = _rays_world(pose)
    oc = pose[:3, 3] - centre
    a, half_b, c = (rays * rays).sum(-1), rays @ oc, oc @ oc - r * r
    disc = half_b ** 2 - a * c
    hit = disc > 0
    t = (-half_b - np.sqrt(np.where(hit, disc, 0.0))) / a
    clear = np.abs(disc) > 1e-4 * a  # away from the silhouette, where a pixel may go either way
    assert hit.sum() > 100
    np.testing.assert_array_equal(prim[clear], np.where(hit, 1, 0)[clear])
    np.testing.assert_allclose(depth[hit & clear], t[hit & clear], rtol=2e-6)
    # behind the sphere the wall is still at 2 m
    np.testing.assert_allclose(depth[~hit & clear], 2.0, atol=1e-6)


def test_tilted_plane_depth_matches_ray_plane_formula():
    tilt = math.radians(35)
    axis_u = (1.0, 0.0, 0.0)
    axis_v = (0.0, math.sin(tilt), math.cos(tilt))
    quad = Quad((2.1, 3.0, 1.4), axis_u, axis_v, 0.5, 0.4, Material(2, 0.01))
    pose = _pose(math.pi / 2 + 0.1, -0.05, (2.0, 1.8, 1.5))
    depth, prim, _ = _render([quad], pose)
    rays = _rays_world(pose)
    n = np.cross(axis_u, axis_v)
    o, c = pose[:3, 3], np.array(quad.center)
    t = ((c - o) @ n) / (rays @ n)
    q = o + t[..., None] * rays - c
    a, b = q @ np.array(axis_u), q @ np.array(axis_v)
    inside = (np.abs(a) < 0.5 - 1e-3) & (np.abs(b) < 0.4 - 1e-3)
    outside = (np.abs(a) > 0.5 + 1e-3) | (np.abs(b) > 0.4 + 1e-3)
    assert inside.sum() > 200 and outside.sum() > 200
    assert (prim[inside] == 1).all() and (prim[outside] == 0).all()
    np.testing.assert_allclose(depth[inside], t[inside], rtol=2e-6)


def test_box_and_cylinder_front_depths():
    # a box whose front face y = 2.9 faces the camera at y = 1 → depth 1.9; a cylinder of radius 0.25 at
    # distance 2.5 on the optical axis of a second camera → D − r at the centre pixel
    box = Box((2.0, 3.2, 1.5), (0.6, 0.3, 0.5), 0.0, Material(1, 0.01))
    depth, prim, _ = _render([box], _pose(math.pi / 2, 0.0, (2.0, 1.0, 1.5)))
    assert (prim[14:35, 20:45] == 1).all()
    np.testing.assert_allclose(depth[prim == 1], 1.9, atol=1e-6)
    cyl = Cylinder((2.0, 3.5, 1.5), 0.25, 0.4, Material(1, 0.01))
    depth, prim, _ = _render([cyl], _pose(math.pi / 2, 0.0, (2.0, 1.0, 1.5)))
    assert prim[24, 32] == 1
    assert depth[24, 32] == pytest.approx(2.5 - 0.25, abs=1e-6)


def test_nearest_surface_wins():
    # a small sphere in front of a box in front of the wall, listed back to front and front to back
    sphere = Sphere((2.0, 2.6, 1.5), 0.15, Material(1, 0.01))
    box = Box((2.0, 3.2, 1.5), (0.5, 0.2, 0.5), 0.4, Material(2, 0.01))
    pose = _pose(math.pi / 2, 0.0, (2.0, 1.5, 1.5))
    for objects, sphere_id in (([sphere, box], 1), ([box, sphere], 2)):
        depth, prim, _ = _render(objects, pose)
        assert prim[24, 32] == sphere_id
        assert depth[24, 32] == pytest.approx(1.1 - 0.15, abs=1e-6)
        assert (depth <= 2.5 + 1e-6).all()  # nothing is deeper than the wall at 2.5 m


def test_every_pixel_lies_on_the_surface_it_hit():
    kinds: set[str] = set()
    for seed in range(8):  # scenes until every kind of primitive has been seen
        scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=60, width=W, height=H, texture_size=16))
        geometry = scene.generated.geometry
        lx, ly, lz = geometry.room.size
        for i in range(0, 60, 6):
            out = scene.render_raw(i)
            depth, prim = out.depth_hw.numpy().astype(np.float64), out.primitive_hw.numpy()
            pose = scene.world_T_cam[i]
            p = pose[:3, 3] + depth[..., None] * _rays_world(pose, scene.K_33)
            room = prim == 0
            wall_dist = np.min(np.abs(np.stack([p[..., 0], lx - p[..., 0], p[..., 1], ly - p[..., 1], p[..., 2],
                                                lz - p[..., 2]])), axis=0)
            assert wall_dist[room].max() < 5e-5
            for k in np.unique(prim[prim > 0]):
                obj, q = geometry.objects[k - 1], p[prim == k]
                kinds.add(type(obj).__name__)
                d = q - np.array(obj.center)
                if isinstance(obj, Sphere):
                    residual = np.linalg.norm(d, axis=1) - obj.radius
                elif isinstance(obj, Box):
                    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
                    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
                    residual = (np.abs(local) - obj.half_size).max(axis=1)
                elif isinstance(obj, Cylinder):
                    residual = np.maximum(np.hypot(d[:, 0], d[:, 1]) - obj.radius, np.abs(d[:, 2]) - obj.half_height)
                else:
                    residual = d @ obj.normal
                assert np.abs(residual).max() < 5e-5, (type(obj).__name__, np.abs(residual).max())  # metres
        if len(kinds) == 4:
            break
    assert kinds == {"Box", "Sphere", "Cylinder", "Quad"}


# --------------------------------------------------------------------------------------------------------------
# multi-view consistency with the project's geometry


def _warp_error(scene: SyntheticScene, dst: int, src: int, perturb: np.ndarray | None = None) -> float:
    image_dst, depth_dst = scene.render(dst)
    image_src, _ = scene.render(src)
    world_T_src = scene.world_T_cam[src] if perturb is None else scene.world_T_cam[src] @ perturb
    src_T_dst = np.linalg.inv(world_T_src) @ scene.world_T_cam[dst]
    src_b4hw = torch.cat([torch.from_numpy(image_src).float().permute(2, 0, 1), torch.ones(1, H * 2, W * 2)])[None]
    warped = inverse_warp(src_b4hw, torch.from_numpy(depth_dst)[None, None],
                          torch.tensor(src_T_dst, dtype=torch.float32)[None],
                          torch.tensor(scene.K_33, dtype=torch.float32)[None])[0]
    valid = warped[3] > 0.999
    assert valid.float().mean() > 0.5
    err = (warped[:3] - torch.from_numpy(image_dst).float().permute(2, 0, 1)).abs().mean(0)
    return float(err[valid].median())


def test_photometric_consistency_of_poses_depth_and_K():
    wrong = np.eye(4)
    wrong[:3, :3] = look_rotation(math.pi / 2 + 0.04, 0.03, 0.02) @ look_rotation(math.pi / 2, 0.0).T
    wrong[:3, 3] = (0.06, -0.04, 0.05)
    for seed in (0, 1):
        scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=30, width=2 * W, height=2 * H, noise_std=0.0,
                                               texture_size=64))
        true_err = _warp_error(scene, 0, 15)
        wrong_err = _warp_error(scene, 0, 15, wrong)
        assert true_err < 2.5, true_err  # grey levels out of 255
        assert wrong_err > 2.5 * true_err, (true_err, wrong_err)


# --------------------------------------------------------------------------------------------------------------
# generator properties


def test_same_seed_same_frames_other_seed_other_frames():
    config = SyntheticConfig(seed=11, n_frames=12, width=W, height=H, texture_size=32, exposure_jitter=0.1,
                             blur_sigma=1.0)
    a, b = SyntheticScene(config), SyntheticScene(config)
    np.testing.assert_array_equal(a.world_T_cam, b.world_T_cam)
    np.testing.assert_array_equal(a.K_33, b.K_33)
    for i in (0, 7, 11):
        (ia, da), (ib, db) = a.render(i), b.render(i)
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(da, db)
    assert a.render(3)[0].dtype == np.uint8 and a.render(3)[1].dtype == np.float32
    other = SyntheticScene(SyntheticConfig(seed=12, n_frames=12, width=W, height=H, texture_size=32))
    assert not np.array_equal(other.world_T_cam, a.world_T_cam)
    # frames() yields the same frames as render(i)
    frames = list(a.frames())
    assert [f.index for f in frames] == list(range(12))
    np.testing.assert_array_equal(frames[7].image_hw3, a.render(7)[0])
    np.testing.assert_array_equal(frames[7].world_T_cam, a.world_T_cam[7])


def test_noise_exposure_and_blur_change_the_image_not_the_depth():
    base = dict(seed=5, n_frames=10, width=W, height=H, texture_size=32)
    clean = SyntheticScene(SyntheticConfig(**base, noise_std=0.0))
    raw = clean.render_raw(4)
    expected = np.clip(np.round(raw.image_hw3.numpy() * 255.0), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(clean.render(4)[0], expected)
    noisy = SyntheticScene(SyntheticConfig(**base, noise_std=3.0)).render(4)[0].astype(np.float64)
    assert 2.0 < (noisy - expected).std() < 4.0
    bright = SyntheticScene(SyntheticConfig(**base, noise_std=0.0, exposure_jitter=0.3))
    blurred = SyntheticScene(SyntheticConfig(**base, noise_std=0.0, blur_sigma=3.0))
    changed = [not np.array_equal(s.render(i)[0], clean.render(i)[0]) for s in (bright, blurred) for i in (2, 6)]
    assert all(changed)
    for s in (bright, blurred):
        np.testing.assert_array_equal(s.render(4)[1], clean.render(4)[1])


def test_depth_mostly_between_half_a_metre_and_six_metres():
    fractions = []
    for seed in range(4):
        scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=150, width=32, height=24, texture_size=16))
        depth = np.concatenate([scene.render(i)[1].ravel() for i in range(0, 150, 15)])
        assert depth.min() > 0
        fractions.append(((depth >= 0.5) & (depth <= 6.0)).mean())
    assert min(fractions) > 0.8 and np.mean(fractions) > 0.9, fractions


def test_trajectory_speed_clearance_and_rigidity():
    for seed in (0, 1, 2):
        scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=300, width=32, height=24, texture_size=16))
        poses = scene.world_T_cam
        assert poses.shape == (300, 4, 4)
        R = poses[:, :3, :3]
        np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (300, 4)))
        speed = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * scene.config.fps
        assert speed.max() < 0.6, speed.max()
        moving = speed[speed > 0.05]
        assert len(moving) > 100 and 0.1 <= np.median(moving) <= 0.5
        cos = np.clip((np.einsum("nij,nij->n", R[:-1], R[1:]) - 1) / 2, -1, 1)
        deg_per_s = np.degrees(np.arccos(cos)) * scene.config.fps
        assert deg_per_s.max() < 400 and np.median(deg_per_s) < 40
        # inside the room, away from objects, at hand height, looking at most a little upwards
        free = scene.generated.free_space
        assert free.at(poses[:, :2, 3]).min() >= PATH_CLEARANCE - 0.06
        assert (poses[:, 2, 3] > 0.9).all() and (poses[:, 2, 3] < 1.9).all()
        assert (poses[:, 2, 2] < math.sin(math.radians(30))).all()


def test_intrinsics_phone_like_at_any_size():
    for seed, (w, h) in enumerate([(320, 256), (97, 61), (640, 480)]):
        scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=2, width=w, height=h, texture_size=16))
        K = scene.K_33
        assert HFOV_RANGE_DEG[0] - 0.5 <= horizontal_fov_deg(K, w) <= HFOV_RANGE_DEG[1] + 0.5
        assert K[1, 1] == pytest.approx(K[0, 0], rel=0.01)
        assert abs(K[0, 2] - (w - 1) / 2) < 0.02 * w and abs(K[1, 2] - (h - 1) / 2) < 0.02 * h
        assert scene.render(1)[0].shape == (h, w, 3)
    K = intrinsics_from_fov(200, 100, 90.0)
    assert K[0, 0] == pytest.approx(100.0) and K[0, 2] == pytest.approx(99.5) and K[1, 2] == pytest.approx(49.5)
    assert horizontal_fov_deg(K, 200) == pytest.approx(90.0)


def test_objects_count_and_room_size():
    for seed in range(3):
        g = SyntheticScene(SyntheticConfig(seed=seed, n_frames=2, width=16, height=16, texture_size=16)).generated
        lx, ly, lz = g.geometry.room.size
        assert 3.0 <= lx <= 8.0 and 3.0 <= ly <= 8.0 and 2.4 <= lz <= 3.2
        assert 10 <= len(g.geometry.objects) <= 40
        for obj in g.geometry.objects:  # every object inside the room
            corners = obj.corners()
            assert (corners >= -1e-6).all() and (corners <= np.array([lx, ly, lz]) + 1e-6).all()
    g = SyntheticScene(SyntheticConfig(seed=0, n_frames=2, width=16, height=16, n_objects=25, texture_size=16))
    assert len(g.generated.geometry.objects) == 25


def test_textures_tile_and_sampler_wraps():
    rng = np.random.default_rng(1)
    for pattern in ("noise", "stripes", "checker", "polygons", "gradient"):
        tex = make_texture(rng, 64, pattern=pattern)
        assert tex.shape == (64, 64, 3) and tex.dtype == np.float32 and 0 <= tex.min() and tex.max() <= 1
        inner = np.abs(np.diff(tex, axis=1)).mean()
        seam = np.abs(tex[:, 0] - tex[:, -1]).mean()
        assert seam < 3 * inner + 1e-3, (pattern, seam, inner)  # the wrap is no edge
    weak = make_texture(rng, 64, weak=True)
    assert weak.std(axis=(0, 1)).max() < 0.05
    levels = mipmaps(make_texture(rng, 16))
    assert [lv.shape[0] for lv in levels] == [16, 8, 4]
    np.testing.assert_allclose(levels[1][0, 0], levels[0][:2, :2].mean(axis=(0, 1)), rtol=1e-6)
    geometry = SceneGeometry(_room(), [], [], (1.0, 1.0, 1.0), _textures(2, 16))
    r = Renderer(geometry, K_TEST, W, H)
    tex = torch.tensor([1, 1, 1, 0])
    x, y = torch.tensor([3.0, 3.0 + 16, 3.0 - 32, 5.0]), torch.tensor([7.0, 7.0 - 16, 7.0 + 48, 2.0])
    rgb = r.sample_texture(tex, x, y, torch.zeros(4)).numpy().T
    t1 = geometry.textures[1][7, 3]
    np.testing.assert_allclose(rgb[:3], np.broadcast_to(t1, (3, 3)), atol=1e-5)
    np.testing.assert_allclose(rgb[3], geometry.textures[0][2, 5], atol=1e-5)
    # half way between the last and the first column: the mean of the two (wrap-around interpolation)
    mid = r.sample_texture(torch.tensor([1]), torch.tensor([15.5]), torch.tensor([4.0]), torch.zeros(1)).numpy()[:, 0]
    np.testing.assert_allclose(mid, 0.5 * (geometry.textures[1][4, 15] + geometry.textures[1][4, 0]), atol=1e-5)
    # level 1 at the centre of a level-1 texel is the 2x2 mean of level 0
    lv1 = r.sample_texture(torch.tensor([0]), torch.tensor([4.5]), torch.tensor([2.5]), torch.ones(1)).numpy()[:, 0]
    np.testing.assert_allclose(lv1, geometry.textures[0][2:4, 4:6].mean(axis=(0, 1)), atol=1e-5)


def test_config_errors():
    for bad in (dict(n_frames=0), dict(width=4), dict(n_objects=99), dict(min_speed=0.6), dict(texture_size=48),
                dict(noise_std=-1.0)):
        with pytest.raises(ConfigError):
            SyntheticScene(SyntheticConfig(**bad))


# --------------------------------------------------------------------------------------------------------------
# on disk


def _read_matrices(path: Path, n_cols: int) -> np.ndarray:
    rows = [np.array(line.split(), dtype=np.float64) for line in path.read_text().splitlines()]
    assert all(len(r) == n_cols for r in rows)
    return np.stack(rows)


def test_write_scene_layout_and_byte_determinism(tmp_path):
    config = SyntheticConfig(seed=2, n_frames=5, width=W, height=H, texture_size=32)
    out = write_scene(config, tmp_path / "scene", progress=False)
    assert out == tmp_path / "scene"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no temporary folder left
    names = [f"{i:05d}.png" for i in range(5)]
    assert sorted(p.name for p in (out / "images").iterdir()) == names
    assert sorted(p.name for p in (out / "depth").iterdir()) == names
    scene = SyntheticScene(config)
    for i, name in enumerate(names):
        image, depth = scene.render(i)
        bgr = cv2.imread(str(out / "images" / name), cv2.IMREAD_UNCHANGED)
        assert bgr.shape == (H, W, 3) and bgr.dtype == np.uint8
        np.testing.assert_array_equal(bgr[..., ::-1], image)  # BGR on disk, as OpenCV writes
        mm = cv2.imread(str(out / "depth" / name), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and mm.shape == (H, W)
        np.testing.assert_array_equal(mm, np.round(depth.astype(np.float64) * 1000).astype(np.uint16))
        assert mm.min() > 0
    poses = _read_matrices(out / "poses.txt", 16).reshape(-1, 4, 4)
    assert poses.shape == (5, 4, 4)
    np.testing.assert_allclose(poses, scene.world_T_cam, rtol=0, atol=1e-15)
    R = poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(_read_matrices(out / "K.txt", 3), scene.K_33, rtol=0, atol=1e-12)
    # the same seed writes the same bytes
    again = write_scene(config, tmp_path / "again", progress=False)
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        assert (again / path.relative_to(out)).read_bytes() == path.read_bytes(), path
    # an existing folder is refused unless overwrite; overwrite replaces it
    with pytest.raises(ConfigError, match="exists"):
        write_scene(config, out, progress=False)
    other = SyntheticConfig(seed=9, n_frames=2, width=W, height=H, texture_size=16)
    write_scene(other, out, progress=False, overwrite=True)
    assert len(list((out / "images").iterdir())) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again", "scene"]


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli_main(["synth", "--out", str(out), "--frames", "3", "--size", "40x30", "--seed", "4",
                     "--no-progress"]) == 0
    assert len(list((out / "images").iterdir())) == 3
    assert cv2.imread(str(out / "images" / "00002.png")).shape == (30, 40, 3)
    assert cli_main(["synth", "--out", str(tmp_path / "bad"), "--size", "40by30"]) == 2
    assert "--size" in capsys.readouterr().err
    assert cli_main(["synth", "--out", str(out), "--frames", "3"]) == 2  # exists
    assert not (tmp_path / "bad").exists()
