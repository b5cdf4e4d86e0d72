"""World options of the synthetic worlds (clutter, photographic surfaces, gloss, lighting, hand-held motion, wide
field of view, sensor, rolling shutter): determinism per seed, ground-truth depth that still matches the geometry,
every option changes the output, credits for every asset used. Tiny images and few frames (fast)."""

from __future__ import annotations

import math
import zipfile

import numpy as np
import pytest

from videomvs.errors import ConfigError
from videomvs.synthetic import SyntheticConfig, SyntheticScene
from videomvs.synthetic import sensor as sensor_mod
from videomvs.synthetic.assets import AssetsMissing, load_index
from videomvs.synthetic.world import ROOMS_OPTIONS, WORLD_OPTIONS

try:
    load_index()
    from videomvs.synthetic.surfaces import photo_textures

    photo_textures()
    MISSING = ""
except AssetsMissing as exc:  # pragma: no cover - CI installs the packages
    MISSING = str(exc).splitlines()[0]
needs_assets = pytest.mark.skipif(bool(MISSING), reason=f"rooms-world assets not installed: {MISSING}")

SIZE = dict(width=48, height=40, texture_size=32)


def _rooms(seed: int, options: tuple[str, ...], n_frames: int = 10) -> SyntheticScene:
    return SyntheticScene(SyntheticConfig(seed=seed, world="rooms", n_frames=n_frames, **SIZE).with_options(options))


def _fingerprint(scene: SyntheticScene, frames=(0, 4, 9)) -> list[bytes]:
    out = [scene.world_T_cam.tobytes(), scene.K_33.tobytes()]
    for i in frames:
        image, depth = scene.render(i)
        out += [image.tobytes(), depth.tobytes()]
    return out


@pytest.fixture(scope="module")
def plain() -> SyntheticScene:
    if MISSING:
        pytest.skip(MISSING)
    return _rooms(5, ())


@pytest.fixture(scope="module")
def full() -> SyntheticScene:
    if MISSING:
        pytest.skip(MISSING)
    return _rooms(5, WORLD_OPTIONS)


@needs_assets
def test_same_seed_same_bytes(full: SyntheticScene) -> None:
    again = _rooms(5, WORLD_OPTIONS)
    assert _fingerprint(full) == _fingerprint(again)
    assert _fingerprint(full) != _fingerprint(_rooms(6, WORLD_OPTIONS))


def test_procedural_camera_options_deterministic() -> None:
    make = lambda: SyntheticScene(SyntheticConfig(seed=2, n_frames=10, **SIZE).with_options(WORLD_OPTIONS))
    a, b = make(), make()
    assert not any(getattr(a.config, name) for name in ROOMS_OPTIONS)  # skipped in the procedural world
    assert a.config.sensor and a.config.handheld
    assert _fingerprint(a) == _fingerprint(b)


@needs_assets
@pytest.mark.parametrize("option", WORLD_OPTIONS)
def test_every_option_changes_the_output(plain: SyntheticScene, option: str) -> None:
    assert _fingerprint(_rooms(5, (option,))) != _fingerprint(plain)


@needs_assets
def test_options_off_change_nothing(plain: SyntheticScene) -> None:
    assert _fingerprint(SyntheticScene(SyntheticConfig(seed=5, world="rooms", n_frames=10, **SIZE))) == \
        _fingerprint(plain)


@needs_assets
def test_image_effects_leave_depth_alone(full: SyntheticScene) -> None:
    """Blur, rolling shutter, noise and JPEG change the image, never the depth: it is the render at the pose."""
    for i in (0, 4, 9):
        _, depth = full.render(i)
        raw = full.render_raw(i)
        np.testing.assert_array_equal(depth, raw.depth_hw.numpy())
        assert np.isfinite(depth).all() and depth.min() > 0


def _reprojection_error(scene: SyntheticScene, a: int, b: int, scale: float = 1.0) -> float:
    """Median relative difference between frame b's depth and frame a's depth (optionally scaled: a wrong depth)
    carried into frame b with the poses."""
    _, da = scene.render(a)
    _, db = scene.render(b)
    K = scene.K_33
    h, w = da.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) * (scale * da)[..., None]
    Ta, Tb = scene.world_T_cam[a], scene.world_T_cam[b]
    rel = np.linalg.inv(Tb) @ Ta
    q = pts.reshape(-1, 3) @ rel[:3, :3].T + rel[:3, 3]
    z = q[:, 2]
    ub = np.round(K[0, 0] * q[:, 0] / z + K[0, 2]).astype(int)
    vb = np.round(K[1, 1] * q[:, 1] / z + K[1, 2]).astype(int)
    ok = (z > 0.1) & (ub >= 0) & (ub < w) & (vb >= 0) & (vb < h)
    assert ok.mean() > 0.3
    return float(np.median(np.abs(db[vb[ok], ub[ok]] - z[ok]) / z[ok]))


@needs_assets
def test_depth_consistent_with_poses(full: SyntheticScene) -> None:
    moved = [i for i in range(1, 10) if np.linalg.norm(full.world_T_cam[i, :3, 3] - full.world_T_cam[0, :3, 3]) > 0.05]
    b = moved[0] if moved else 9
    assert _reprojection_error(full, 0, b) < 0.01
    assert _reprojection_error(full, 0, b, scale=1.1) > 0.05


@needs_assets
def test_credits_for_every_asset(full: SyntheticScene) -> None:
    credits = full.generated.credits
    assert all(c.author and c.licence and c.source for c in credits)
    models = {c.name for c in credits if c.kind == "model"}
    placed = {o["name"] for o in full.generated.objects if o["kind"] not in ("picture",)}
    assert placed <= models
    photos = [c for c in credits if c.library == "ufoai-textures"]
    assert photos, "photo_surfaces used no photographic texture"
    for c in photos:
        archive, member = c.source.rsplit(":", 1)
        with zipfile.ZipFile(archive) as zf:
            assert member in zf.namelist()
    # every texture slot comes from a credited asset or a credited model: slots ≤ textures credited + models' own
    assert len({c.source for c in credits}) == len(credits)


@needs_assets
def test_clutter_adds_small_objects(plain: SyntheticScene) -> None:
    cluttered = _rooms(5, ("clutter",))
    n_small = lambda s: sum(o["kind"] == "small" for o in s.generated.objects)
    assert n_small(cluttered) >= n_small(plain) + 5
    assert cluttered.generated.info["n_small"] == n_small(cluttered)


@needs_assets
def test_glossy_sets_specular_and_lighting_adds_lights(plain: SyntheticScene) -> None:
    glossy = _rooms(5, ("glossy",))
    assert any(m.specular > 0 for m in glossy.generated.materials)
    assert all(m.specular == 0 for m in plain.generated.materials)
    lit = _rooms(5, ("lighting",))
    assert len(lit.generated.lights) > len(plain.generated.lights)


def test_handheld_motion_speeds_and_rotation() -> None:
    fps = 30.0
    scene = SyntheticScene(SyntheticConfig(seed=4, n_frames=240, fps=fps, width=16, height=16, texture_size=8,
                                           handheld=True))
    T = scene.world_T_cam
    speed = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * fps
    moving = speed[speed > 0.05]
    assert 0.3 <= np.median(moving) <= 1.25 and speed.max() <= 1.4
    rel = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))) * fps
    assert np.percentile(angle, 95) <= 65.0
    plain = SyntheticScene(SyntheticConfig(seed=4, n_frames=240, fps=fps, width=16, height=16, texture_size=8))
    assert np.median(np.linalg.norm(np.diff(plain.world_T_cam[:, :3, 3], axis=0), axis=1) * fps) < np.median(moving)


def test_wide_fov_range() -> None:
    from videomvs.synthetic.intrinsics import horizontal_fov_deg

    fovs = [horizontal_fov_deg(SyntheticScene(SyntheticConfig(seed=s, n_frames=2, width=64, height=48,
                                                              texture_size=8, wide_fov=True)).K_33, 64)
            for s in range(12)]
    assert 49.0 <= min(fovs) and max(fovs) <= 91.0 and max(fovs) - min(fovs) > 15.0


def test_sensor_helpers() -> None:
    rng = np.random.default_rng(0)
    model = sensor_mod.draw_sensor(rng, 10, 30.0, sensor=True, rolling_shutter=True)
    times = sensor_mod.render_times(model, 20.0)
    assert len(times) % 2 == 1 and times[len(times) // 2] == 0.0
    w = sensor_mod.row_weights(model, times, 40)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-9)
    assert not np.allclose(w[0], w[-1])  # rolling shutter: top and bottom rows see different times
    poses = SyntheticScene(SyntheticConfig(seed=1, n_frames=5, width=16, height=16, texture_size=8)).world_T_cam
    np.testing.assert_array_equal(sensor_mod.interpolate_pose(poses, 2.0), poses[2])
    mid = sensor_mod.interpolate_pose(poses, 2.5)
    np.testing.assert_allclose(mid[:3, :3].T @ mid[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(mid[:3, 3], 0.5 * (poses[2, :3, 3] + poses[3, :3, 3]))
    image = (np.arange(48 * 40 * 3) % 251).astype(np.uint8).reshape(40, 48, 3)
    assert not np.array_equal(sensor_mod.jpeg_roundtrip(image, 70), image)


def test_rooms_only_options_refused_in_procedural() -> None:
    with pytest.raises(ConfigError, match="clutter"):
        SyntheticConfig(seed=0, clutter=True).validate()
    with pytest.raises(ConfigError, match="unknown world option"):
        SyntheticConfig(seed=0).with_options(("sparkles",))
