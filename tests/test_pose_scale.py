"""benchmarks/pose_scale.py: cost-volume reliance (depth ratio under scaled camera translations)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

SPEC = importlib.util.spec_from_file_location("pose_scale", Path(__file__).resolve().parents[1] / "benchmarks"
                                              / "pose_scale.py")
pose_scale = importlib.util.module_from_spec(SPEC)
SPEC.loader.exec_module(pose_scale)


def test_reliance_of_constructed_depths() -> None:
    rng = np.random.default_rng(0)
    reference = [rng.uniform(0.5, 5.0, (8, 10)) for _ in range(4)]
    for factor in (0.8, 1.25):
        follows = pose_scale.median_ratio([d * factor for d in reference], reference)
        assert follows == pytest.approx(factor)
        assert pose_scale.reliance(follows, factor) == pytest.approx(1.0)
        monocular = pose_scale.median_ratio(reference, reference)
        assert pose_scale.reliance(monocular, factor) == pytest.approx(0.0)
    half = pose_scale.median_ratio([d * math.sqrt(1.25) for d in reference], reference)
    assert pose_scale.reliance(half, 1.25) == pytest.approx(0.5)


def test_scaled_scene_scales_translations_only() -> None:
    class Tiny:
        world_T_cam = np.stack([np.eye(4)] * 2)
        names = ["a.png", "b.png"]
        image_size = (4, 4)
        K = np.eye(3)

        def __len__(self):
            return 2

    Tiny.world_T_cam[1, :3, 3] = (1.0, 2.0, 3.0)
    scaled = pose_scale.ScaledScene(Tiny(), 1.25)
    np.testing.assert_array_equal(scaled.world_T_cam[1, :3, 3], [1.25, 2.5, 3.75])
    np.testing.assert_array_equal(scaled.world_T_cam[:, :3, :3], Tiny.world_T_cam[:, :3, :3])


@pytest.mark.parametrize("network", ["pair", "fusion"])
def test_measure_on_a_tiny_scene(tmp_path: Path, network: str) -> None:
    import torch

    from videomvs.data.scene import load_scene
    from videomvs.models import build_network
    from videomvs.synthetic import SyntheticConfig, write_scene
    from videomvs.weights import save_weights

    scene_dir = write_scene(SyntheticConfig(seed=1, n_frames=24, width=64, height=48, texture_size=16, fps=10.0),
                            tmp_path / "scene", progress=False)
    torch.manual_seed(0)
    weights = save_weights(build_network(network, hyper_channels=4, n_planes=8), tmp_path / "w.safetensors",
                           provenance={"source": "test"})
    result = pose_scale.measure(load_scene(scene_dir), weights, network_size=(64, 64))
    assert result["network"] == network and result["keyframes"] >= 2
    assert result["same_keyframes"]
    assert result["online_vs_bulk"] < 1e-5
    for v in result["factors"].values():
        assert math.isfinite(v["ratio"]) and v["ratio"] > 0 and math.isfinite(v["reliance"])
    assert "| mean |" in pose_scale.table(result)
    json.dumps(result)
