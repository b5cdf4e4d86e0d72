"""bfloat16 inference: BatchNorm folding, the prepared network's layout and dtypes, accuracy against float32 on real
frames with the bundled weights and with the official-recipe paper networks, and ``--dtype bfloat16`` end to end.

The accuracy and end-to-end tests need a CPU with native bf16 (AMX-BF16 / AVX512-BF16): elsewhere bfloat16 is
emulated, several times slower than float32, and they are skipped with that reason. What a CPU without native bf16
does with ``--dtype bfloat16`` is tested everywhere, in ``test_precision.py``."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import torch

from _conformance import HOLOLENS, VIDEOMVS, build_official_weights
from conftest import randomise_batchnorms
from videomvs import cpu
from videomvs.models import build_network
from videomvs.models.inference import fold_batchnorms, for_inference, full_dtype, torch_dtype
from videomvs.online import OnlineDepthPredictor
from videomvs.weights import bundled_weights, load_weights


native_bf16 = pytest.mark.skipif(not cpu.bf16_supported(),
                                 reason="needs a CPU with native bf16 (amx_bf16 or avx512_bf16): emulated bf16 is "
                                        "several times slower than float32 here")


def test_dtype_names():
    assert torch_dtype("bfloat16") is torch.bfloat16 and torch_dtype("float64") is torch.float64
    assert full_dtype(torch.bfloat16) is torch.float32 and full_dtype(torch.float64) is torch.float64
    with pytest.raises(ValueError, match="unknown dtype"):
        torch_dtype("int8")


def test_folding_batchnorms_keeps_the_float64_function():
    torch.manual_seed(0)
    model = build_network("pair", n_planes=8, hyper_channels=4).double().eval()
    randomise_batchnorms(model)
    x = torch.randn(1, 3, 64, 64, dtype=torch.float64)
    before = model.features(x)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    assert fold_batchnorms(model) == n_bn  # every BatchNorm of this architecture follows a convolution
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    for a, b in zip(before, model.features(x)):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


def test_prepared_network_layout_and_dtypes():
    model = build_network("fusion", n_planes=8, hyper_channels=4).eval()
    prepared = for_inference(model, torch.bfloat16)
    assert prepared is not model and any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    conv = prepared.encoder.aggregator0[0]
    assert conv.weight.dtype == torch.bfloat16
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    head = prepared.decoder.head_full.head[0]
    assert head.weight.dtype == torch.float32  # depth heads stay float32, never rounded
    assert torch.equal(head.weight, model.decoder.head_full[0].weight)
    assert for_inference(model, torch.float64) is model  # float64 runs the network as it is
    assert for_inference(prepared, torch.bfloat16) is prepared  # a prepared copy is not prepared twice
    with pytest.raises(ValueError, match="prepared for bfloat16"):
        for_inference(prepared, torch.float32)


def _stream_depths(model, dtype, frames, K, image_size, network_size):
    predictor = OnlineDepthPredictor(model, K, image_size, network_size=network_size, dtype=dtype, keep_outputs=True)
    out = []
    for i, (image, pose) in enumerate(frames):
        p = predictor.step(image, pose, index=i)
        if p is not None:
            out.append(p)
    return out


def _hololens_frames(n: int):
    from videomvs.data.scene import load_scene

    scene = load_scene(HOLOLENS, check_files=False, max_frames=n)
    return scene, [(scene.image(i), scene.world_T_cam[i]) for i in range(n)]


@pytest.mark.shared
@pytest.mark.slow
@native_bf16
def test_bundled_fusion_bf16_close_to_float32_on_hololens():
    scene, frames = _hololens_frames(40)
    model = load_weights(bundled_weights("fusion"))
    size = tuple(model.weights_metadata["provenance"]["input_size"])
    fp32 = _stream_depths(model, "float32-exact", frames, scene.K, scene.image_size, size)
    bf16 = _stream_depths(model, torch.bfloat16, frames, scene.K, scene.image_size, size)
    assert len(fp32) == len(bf16) >= 10
    assert [p.index for p in fp32] == [p.index for p in bf16]
    r = np.concatenate([(np.abs(b.depth_hw - a.depth_hw) / a.depth_hw).ravel() for a, b in zip(fp32, bf16)])
    assert np.isfinite(r).all()
    assert np.median(r) < 0.02 and np.percentile(r, 99) < 0.15
    state = bf16[-1].output.state
    assert state.hidden.dtype == torch.float32 and state.depth_b1hw.dtype == torch.float32  # state stays float32
    assert bf16[-1].output.depth.depth_full.dtype == torch.float32


@pytest.fixture(scope="module")
def official(tmp_path_factory):
    return build_official_weights(tmp_path_factory.mktemp("official-bf16"))


@pytest.mark.shared
@pytest.mark.slow
@native_bf16
def test_paper_networks_bf16_no_worse_than_a_plain_cast(official):
    """The conformance recipe weights (paper networks, untrained and numerically sensitive: a plain bf16 cast moves
    their depth by ~20 % median) on the fixture's keyframes: the prepared bf16 network is no worse than the plain
    cast, and finite."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bf16_accuracy import relative_differences

    for network in ("pair", "fusion"):
        model = load_weights(official[network], network=network)
        fast = relative_differences(model, for_inference(model, torch.bfloat16), network, plain=False, limit=4)
        naive = relative_differences(model, load_weights(official[network], network=network).to(torch.bfloat16),
                                     network, plain=True, limit=4)
        assert np.isfinite(fast).all()
        assert np.median(fast) <= 1.1 * np.median(naive), network


@pytest.mark.shared
@pytest.mark.slow
@native_bf16
def test_predict_bfloat16_end_to_end(tmp_path):
    out = tmp_path / "bf16"
    proc = subprocess.run(VIDEOMVS + ["predict", str(HOLOLENS), "--out", str(out), "--max-frames", "30",
                                      "--dtype", "bfloat16", "--no-progress", "--threads", "2"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 < metrics["mean"]["abs_rel"] < 0.6
    config = json.loads((out / "config.json").read_text())
    assert "bfloat16" in json.dumps(config)


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.bfloat16, 0.02)])
@pytest.mark.parametrize("act", [torch.nn.ReLU, torch.nn.ReLU6])
def test_fused_convolutions_equal_the_plain_modules(dtype, tol, act):
    """Pre-packed (float32 everywhere; bfloat16 where oneDNN packs it, else the plain fallback) convolution + ReLU /
    ReLU6 equals the modules it replaces."""
    from videomvs.models.efficientnet import SameConv2d, SameDepthwiseConv2d
    from videomvs.models.inference import FusedConv2d, fuse_convolutions

    torch.manual_seed(0)
    for shape, conv in (((1, 64, 4, 5), torch.nn.Conv2d(64, 128, 3, padding=1)),
                        ((2, 32, 33, 40), torch.nn.Conv2d(32, 32, 5, padding=2, stride=2, groups=32, bias=False)),
                        # EfficientNet-Lite0's TensorFlow-"same" convolutions pad in their forward (odd and even sizes)
                        ((1, 16, 32, 40), SameConv2d(16, 24, 3, stride=2)),
                        ((1, 24, 33, 41), SameDepthwiseConv2d(24, 5, stride=2)),
                        ((1, 24, 16, 20), SameDepthwiseConv2d(24, 3, stride=1))):
        block = torch.nn.Sequential(conv, torch.nn.Identity(), act(inplace=True))
        block = block.to(dtype).to(memory_format=torch.channels_last).eval()
        x = 4 * torch.randn(shape).to(dtype).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            expected = block(x.clone())
            fused = torch.nn.Sequential(*block)  # same modules, replaced in place below
            assert fuse_convolutions(fused) == 1
            assert isinstance(fused[0], FusedConv2d) and isinstance(fused[2], torch.nn.Identity)
            assert fused[0].activation == ("relu6" if act is torch.nn.ReLU6 else "relu")
            got = fused(x)
            again = fused(x)  # the packed weight is reused
        assert got.shape == expected.shape
        assert got.is_contiguous(memory_format=torch.channels_last) and got.dtype == dtype
        assert float((got.float() - expected.float()).abs().max()) <= tol * float(expected.abs().max())
        assert torch.equal(got, again)
        if act is torch.nn.ReLU6:
            assert float(got.max()) <= 6.0


def test_float32_head_tap_form_equals_the_convolution():
    from videomvs.models.blocks import depth_head
    from videomvs.models.inference import _Float32Head

    torch.manual_seed(0)
    head = depth_head(8).eval()
    x = torch.randn(2, 8, 9, 11).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    expected = head(x.float())
    wrapped = _Float32Head(head)
    assert wrapped.tap_form
    got = wrapped(x)
    assert got.dtype == torch.float32 and torch.allclose(got, expected, rtol=0, atol=1e-6)


def test_cat_channels_equals_torch_cat():
    from videomvs.models.blocks import cat_channels

    parts = [torch.randn(2, c, 5, 7) for c in (3, 1, 4)]
    expected = torch.cat(parts, dim=1)
    assert torch.equal(cat_channels(parts), expected)
    last = [p.contiguous(memory_format=torch.channels_last) for p in parts]
    got = cat_channels(last)
    assert torch.equal(got, expected) and got.is_contiguous(memory_format=torch.channels_last)
