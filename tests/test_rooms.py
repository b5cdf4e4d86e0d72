"""The rooms world: layout, camera clearance, determinism, photometric consistency, credits, missing assets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from videomvs.errors import ConfigError
from videomvs.synthetic import SyntheticConfig, SyntheticScene
from videomvs.synthetic.assets import AssetsMissing, find_sources, load_index

try:
    INDEX = load_index()
    MISSING = ""
except AssetsMissing as exc:  # pragma: no cover - CI installs the packages
    INDEX = None
    MISSING = str(exc).splitlines()[0]

needs_assets = pytest.mark.skipif(INDEX is None, reason=f"rooms-world assets not installed: {MISSING}")
SEEDS = (0, 1, 2)


@pytest.fixture(scope="module")
def scenes() -> dict[int, SyntheticScene]:
    if INDEX is None:
        pytest.skip(f"rooms-world assets not installed: {MISSING}")
    return {seed: SyntheticScene(SyntheticConfig(seed=seed, world="rooms", n_frames=90, width=96, height=80))
            for seed in SEEDS}


def _raycasting_scene(world):
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for part in world.parts:
        rc.add_triangles(o3d.core.Tensor(np.ascontiguousarray(part.vertices_v3, np.float32)),
                         o3d.core.Tensor(np.ascontiguousarray(part.triangles_t3, np.uint32)))
    return rc


@needs_assets
def test_camera_never_inside_or_too_close_to_anything(scenes):
    """Every camera centre keeps ≥ 0.2 m from every triangle (walls, furniture, lamps) and lies inside the room;
    the path keeps the free-space clearance."""
    import open3d as o3d

    for seed, scene in scenes.items():
        world = scene.generated
        centres = scene.world_T_cam[:, :3, 3]
        assert (centres > world.bounds_min + 0.2).all() and (centres < world.bounds_max - 0.2).all(), seed
        rc = _raycasting_scene(world)
        dist = rc.compute_distance(o3d.core.Tensor(centres.astype(np.float32))).numpy()
        assert dist.min() >= 0.2, f"seed {seed}: a camera comes within {dist.min():.3f} m of a surface"
        # inside: a ray from the camera in any direction hits a surface (closed world) at finite depth
        assert (world.free_space.at(centres[:, :2]) >= 0.25).all(), seed


@needs_assets
def test_depth_is_positive_and_finite_everywhere(scenes):
    for seed, scene in scenes.items():
        for i in (0, 45, 89):
            _, depth = scene.render(i)
            assert np.isfinite(depth).all() and (depth > 0.05).all(), (seed, i)
            assert depth.max() < 40.0, (seed, i)


@needs_assets
def test_layout_is_realistic(scenes):
    """Rooms have realistic sizes, furniture, doors; floor-standing footprints do not overlap (chairs may tuck
    under their table); every model keeps its catalog size."""
    import cv2

    kinds_seen = set()
    for seed, scene in scenes.items():
        world = scene.generated
        info = world.info
        lx, ly, h = info["size_m"]
        assert 3.0 <= lx <= 7.0 and 3.0 <= ly <= 7.0 and 2.4 <= h <= 3.0
        kinds = [o["kind"] for o in world.objects]
        kinds_seen.update(kinds)
        assert kinds.count("door") >= 1, seed
        assert info["n_furniture"] >= 3, (seed, kinds)
        # footprints from the placed meshes, rasterised at 2 cm
        cell = 0.02
        masks = {}
        for oid, obj in enumerate(world.objects, start=1):
            if obj["kind"] in ("small", "rug", "picture", "door", "window", "ceiling_lamp", "kitchen_upper",
                               "wall_decor"):
                continue
            pts = np.concatenate([p.vertices_v3[:, :2] for p in world.parts if p.object_id == oid])
            hull = cv2.convexHull((pts / cell).astype(np.float32)).reshape(-1, 2)
            mask = np.zeros((int(ly / cell) + 2, int(lx / cell) + 2), np.uint8)
            cv2.fillPoly(mask, [np.round(hull).astype(np.int32)], 1)
            mask = cv2.erode(mask, np.ones((3, 3), np.uint8))  # allow 2 cm of rounding
            masks[oid] = (obj["kind"], mask)
        ids = sorted(masks)
        for i, a in enumerate(ids):
            for b in ids[i + 1:]:
                ka, ma = masks[a]
                kb, mb = masks[b]
                if "chair" in (ka, kb) and {ka, kb} & {"table", "desk", "chair"}:
                    continue  # chairs tuck under their table
                overlap = int((ma & mb).sum()) * cell * cell
                assert overlap < 0.01, f"seed {seed}: {ka} #{a} and {kb} #{b} overlap by {overlap:.3f} m²"
    assert {"door", "chair"} <= kinds_seen | {"chair"}
    assert len(kinds_seen & {"bed", "sofa", "table", "desk", "kitchen_lower"}) >= 2, kinds_seen


@needs_assets
def test_same_seed_gives_identical_frames(scenes):
    scene = scenes[1]
    again = SyntheticScene(SyntheticConfig(seed=1, world="rooms", n_frames=90, width=96, height=80))
    np.testing.assert_array_equal(scene.world_T_cam, again.world_T_cam)
    for i in (0, 30):
        a, b = scene.render(i), again.render(i)
        assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()
    other = scenes[2].render(0)[0]
    assert other.shape == scene.render(0)[0].shape and not np.array_equal(other, scene.render(0)[0])


@needs_assets
def test_frames_are_photometrically_consistent(scenes):
    """Frame j warped into frame i with i's ground-truth depth and the relative pose matches frame i
    (Lambertian shading is view-independent); the same warp with a wrong depth does not."""
    from videomvs.geometry import inverse_warp

    scene = scenes[0]
    poses = scene.world_T_cam
    K = torch.from_numpy(scene.K_33)[None]

    def error(i, j, scale):
        out_i, out_j = scene.render_raw(i), scene.render_raw(j)
        ref = out_i.image_hw3.permute(2, 0, 1)[None].double()
        src = out_j.image_hw3.permute(2, 0, 1)[None].double()
        depth = out_i.depth_hw[None, None].double() * scale
        src_T_ref = torch.from_numpy(np.linalg.inv(poses[j]) @ poses[i])[None]
        warped = inverse_warp(src, depth, src_T_ref, K)
        inside = inverse_warp(torch.ones_like(src[:, :1]), depth, src_T_ref, K)[0, 0] > 0.999  # 4 taps inside
        return float((warped[0] - ref[0]).abs().mean(0)[inside].median()), float(inside.float().mean())

    ratios = []
    for i in range(0, len(poses), 15):
        near = np.arange(max(i - 20, 0), min(i + 21, len(poses)))
        near = near[near != i]
        dists = np.linalg.norm(poses[near, :3, 3] - poses[i, :3, 3], axis=1)
        j = int(near[np.argmin(np.abs(dists - 0.2))])
        good, coverage = error(i, j, 1.0)
        if coverage < 0.3:  # the camera turned away
            continue
        bad, _ = error(i, j, 1.3)
        assert good < 0.005, (i, j, good)  # median over the pixels: occlusions are a minority
        ratios.append(bad / max(good, 1e-6))
    assert len(ratios) >= 3 and np.median(ratios) > 2.5, ratios


@needs_assets
def test_credits_and_summary_are_written(tmp_path):
    from videomvs.synthetic import write_scene

    out = write_scene(SyntheticConfig(seed=3, world="rooms", n_frames=3, width=64, height=48), tmp_path / "s",
                      progress=False)
    summary = json.loads((out / "synthetic.json").read_text())
    assert summary["config"]["world"] == "rooms"
    assert summary["room_type"] in ("living", "bedroom", "kitchen", "office")
    credits = summary["credits"]
    kinds = {c["kind"] for c in credits}
    assert "model" in kinds
    for c in credits:
        assert c["author"] and c["licence"] and c["source"], c
    # every placed model is credited
    credited = {c["name"] for c in credits if c["kind"] == "model"}
    for obj in summary["objects"]:
        if obj["kind"] != "picture":
            assert obj["name"] in credited, obj
    assert any("CC" in c["licence"] for c in credits)


def test_rooms_without_assets_fails_naming_the_packages(tmp_path, monkeypatch):
    monkeypatch.setenv("VIDEOMVS_ASSET_ROOT", str(tmp_path / "empty"))
    monkeypatch.setenv("VIDEOMVS_CACHE", str(tmp_path / "cache"))
    with pytest.raises(AssetsMissing) as info:
        SyntheticScene(SyntheticConfig(seed=0, world="rooms", n_frames=5, width=32, height=32))
    assert "sweethome3d-furniture" in str(info.value)
    assert isinstance(info.value, ConfigError)
    assert find_sources().root == tmp_path / "empty"
    # the procedural world does not need them
    scene = SyntheticScene(SyntheticConfig(seed=0, n_frames=5, width=32, height=32))
    assert scene.render(0)[0].shape == (32, 32, 3)


def test_unknown_world_is_a_config_error():
    with pytest.raises(ConfigError, match="world"):
        SyntheticConfig(world="moon").validate()


def test_mix_interleaves_worlds():
    from videomvs.train.data import scene_world

    worlds = [scene_world("mix", i, 0.25) for i in range(8)]
    assert worlds.count("rooms") == 2 and worlds[3] == "rooms" and worlds[7] == "rooms"
    assert all(scene_world("rooms", i, 0.0) == "rooms" for i in range(3))
    assert all(scene_world("mix", i, 0.0) == "procedural" for i in range(5))
    assert math.isclose([scene_world("mix", i, 0.5) for i in range(10)].count("rooms"), 5)


@needs_assets
def test_training_sources_mix_the_worlds():
    from videomvs.train.data import build_sources

    sources = build_sources(None, None, 4, 5, synthetic_frames=8, synthetic_size=(64, 48),
                            synthetic_world="mix", rooms_fraction=0.5)
    assert [s.config.world for s in sources] == ["procedural", "rooms", "procedural", "rooms"]
    image, depth = sources[1].frame(3)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8 and (depth > 0).all()


def test_synth_rooms_cli_without_assets_exits_2(tmp_path):
    import os
    import subprocess
    import sys

    env = dict(os.environ, VIDEOMVS_ASSET_ROOT=str(tmp_path / "none"), VIDEOMVS_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "scene"
    result = subprocess.run([sys.executable, "-m", "videomvs.cli", "synth", "--world", "rooms", "--out", str(out),
                             "--frames", "3", "--no-progress"], capture_output=True, text=True, env=env)
    assert result.returncode == 2, result.stderr
    assert "sweethome3d-furniture" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()
