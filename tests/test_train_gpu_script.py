"""scripts/train_gpu.py and the device-side synthetic batches it trains on, exercised on the CPU with tiny sizes
(the same code renders and trains on CUDA with --device cuda)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from videomvs.train.data import Augmentation
from videomvs.train.device_data import DeviceSyntheticBatches

REPO = Path(__file__).resolve().parents[1]


def _configs(n: int = 1):
    from videomvs.synthetic import SyntheticConfig

    return [SyntheticConfig(seed=5 + i, n_frames=40, width=64, height=64, texture_size=64, fps=10.0) for i in range(n)]


def test_device_batches_layout_determinism_and_scale_augmentation() -> None:
    plain = DeviceSyntheticBatches(_configs(), 2, "cpu", augmentation=None)
    scaled = DeviceSyntheticBatches(_configs(), 2, "cpu", augmentation=Augmentation(
        color_jitter=False, random_reverse=False, scale_augmentation=True, scale_range=(0.7, 1.4),
        scale_range_narrow=None))
    a, b = plain.batch(3, 4), plain.batch(3, 4)
    assert a["images"].shape == (4, 2, 3, 64, 64) and a["depths"].shape == (4, 2, 1, 64, 64)
    assert a["world_T_cam"].shape == (4, 2, 4, 4) and a["K"].shape == (4, 3, 3)
    assert all(torch.equal(a[k], b[k]) for k in a)  # batch k is a function of (seed, k)
    assert not torch.equal(plain.batch(4, 4)["images"], a["images"])
    # without augmentation: the scene's own render, ImageNet-normalised, and its intrinsics
    scene, indices = plain.samples[int(np.random.default_rng([0, 3]).integers(0, len(plain), size=4)[0])]
    image, depth = plain.scenes[scene].render_torch(indices[0])
    mean = torch.tensor([0.485, 0.456, 0.406]).view(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(3, 1, 1)
    assert torch.allclose(a["images"][0, 0], (image.permute(2, 0, 1).float() / 255.0 - mean) / std, atol=1e-5)
    assert torch.allclose(a["depths"][0, 0, 0], depth)
    assert torch.allclose(a["K"][0], torch.as_tensor(plain.scenes[scene].K_33, dtype=torch.float32))
    # the geometric scale multiplies depths and translations alike, and leaves rotations alone
    s = scaled.batch(3, 4)
    valid = a["depths"] > 0
    ratio = s["depths"][valid] / a["depths"][valid]
    per_sample = ratio.view(-1)
    factor = float(per_sample[0])
    assert 0.7 <= factor <= 1.4 and factor != pytest.approx(1.0)
    first = (s["depths"][0] / a["depths"][0].clamp(min=1e-6))[a["depths"][0] > 0]
    assert torch.allclose(first, torch.full_like(first, factor), rtol=1e-5)
    t_ratio = s["world_T_cam"][0, :, :3, 3] / a["world_T_cam"][0, :, :3, 3]
    assert torch.allclose(t_ratio, torch.full_like(t_ratio, factor), rtol=1e-4)
    assert torch.equal(s["world_T_cam"][0, :, :3, :3], a["world_T_cam"][0, :, :3, :3])


def test_device_batches_errors() -> None:
    from videomvs.synthetic import SyntheticConfig

    with pytest.raises(ValueError, match="at least one"):
        DeviceSyntheticBatches([], 2, "cpu")
    mixed = [*_configs(), SyntheticConfig(seed=9, n_frames=40, width=96, height=64, texture_size=64)]
    with pytest.raises(ValueError, match="one size"):
        DeviceSyntheticBatches(mixed, 2, "cpu")


def _script(out: Path, *extra: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(REPO / "scripts" / "train_gpu.py"), "--out", str(out), "--device", "cpu",
           "--preset", "small", "--n-planes", "8", "--hyper-channels", "4", "--size", "64x64", "--scenes", "1",
           "--frames", "40", "--texture-size", "64", "--pair-batch", "2", "--fusion-batch", "1",
           "--subsequence-length", "3", "--log-every", "1", "--bn-recalibration-batches", "1", "--no-progress", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, env={"OMP_NUM_THREADS": "1", "PATH": "", **(env or {})})


@pytest.mark.slow
def test_train_gpu_script_trains_both_networks_and_exports_fp16(tmp_path: Path) -> None:
    from videomvs.weights import load_weights, read_metadata

    out = tmp_path / "gpu"
    done = _script(out, "--max-pair-steps", "3", "--max-fusion-steps", "6")
    assert done.returncode == 0, done.stderr
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in rows] == ["all"] * 3 + ["cell_decoder", "fpn_encoder"] + ["everything"] * 4 + [
        "cell_finetune"]
    assert [r["step"] for r in rows] == list(range(1, 11))
    assert all(np.isfinite(r["loss"]) for r in rows)
    report = json.loads((out / "report.json").read_text())
    assert [p["steps"] for p in report["phases"]] == [3, 1, 1, 4, 1]
    pair_meta = read_metadata(out / "pairnet.safetensors")
    fusion_meta = read_metadata(out / "fusionnet.safetensors")
    assert pair_meta["network"] == "pair" and fusion_meta["network"] == "fusion"
    assert pair_meta["provenance"]["step"] == 3 and fusion_meta["provenance"]["step"] == 10
    assert fusion_meta["provenance"]["input_size"] == [64, 64]  # 5:4 at the training height, in 32s
    assert fusion_meta["provenance"]["train_size"] == [64, 64] and fusion_meta["arch"]["n_planes"] == 8
    from safetensors import safe_open

    with safe_open(str(out / "fusionnet.safetensors"), "pt") as f:
        assert f.get_tensor("cell.conv.weight").dtype == torch.float16
    model = load_weights(out / "fusionnet.safetensors")
    assert model.network_name == "fusion" and not model.training
    # an existing result is not overwritten without --overwrite
    before = (out / "report.json").read_bytes()
    again = _script(out, "--max-pair-steps", "1", "--max-fusion-steps", "4")
    assert again.returncode == 2 and "--overwrite" in again.stderr
    assert (out / "report.json").read_bytes() == before


@pytest.mark.slow
def test_train_gpu_script_time_budget_and_missing_cuda(tmp_path: Path) -> None:
    done = _script(tmp_path / "timed", "--minutes", "0.02")
    assert done.returncode == 0, done.stderr
    phases = json.loads((tmp_path / "timed" / "report.json").read_text())["phases"]
    assert len(phases) == 5 and all(p["steps"] >= 1 for p in phases)
    if not torch.cuda.is_available():
        missing = subprocess.run([sys.executable, str(REPO / "scripts" / "train_gpu.py"), "--out",
                                  str(tmp_path / "cuda")], capture_output=True, text=True)
        assert missing.returncode == 2 and "CUDA is not available" in missing.stderr
        assert not (tmp_path / "cuda").exists()


def test_device_batches_share_scenes_and_cache() -> None:
    pairs = DeviceSyntheticBatches(_configs(), 2, "cpu", augmentation=None)
    subsequences = DeviceSyntheticBatches(_configs(), 3, "cpu", augmentation=None, share_with=pairs)
    assert subsequences.scenes is pairs.scenes and len(subsequences) != len(pairs)
    batch = subsequences.batch(0, 2)
    assert batch["images"].shape == (2, 3, 3, 64, 64)
    assert sum(len(c) for c in pairs._cache) >= 3  # frames rendered for the subsequences are cached once
    with pytest.raises(ValueError, match="same scene"):
        DeviceSyntheticBatches(_configs(2), 2, "cpu", share_with=pairs)


@pytest.mark.slow
def test_train_gpu_script_lite0_backbone_on_the_mixed_world(tmp_path: Path) -> None:
    from videomvs.synthetic.assets import AssetsMissing, load_index
    from videomvs.weights import read_metadata

    try:
        load_index()
    except AssetsMissing as exc:  # pragma: no cover - CI installs the packages
        pytest.skip(f"rooms-world assets not installed: {str(exc).splitlines()[0]}")
    out = tmp_path / "lite0"
    done = _script(out, "--backbone", "efficientnet-lite0", "--world", "mix", "--scenes", "2", "--max-pair-steps", "1",
                   "--max-fusion-steps", "4", env={"XDG_CACHE_HOME": str(tmp_path / "cache")})
    assert done.returncode == 0, done.stderr
    assert "EfficientNet-Lite0 ImageNet weights" in done.stderr and "world mix" in done.stderr
    config = json.loads((out / "report.json").read_text())["config"]
    assert config["backbone"] == "efficientnet-lite0" and config["world"] == "mix"
    for name in ("pairnet.safetensors", "fusionnet.safetensors"):
        assert read_metadata(out / name)["arch"]["backbone"] == "efficientnet-lite0"
    bad = _script(tmp_path / "bad", "--world", "mix", "--rooms-fraction", "1.5")
    assert bad.returncode == 2 and "--rooms-fraction" in bad.stderr and not (tmp_path / "bad").exists()
