"""Precision chosen from what the CPU can do: the capability probe, ``--dtype auto``, the float32 fast path
(BatchNorms folded, activations fused, packed channels-last convolutions) against the network as it is, and what
a CPU without native bfloat16 does with ``--dtype bfloat16`` — simulated, so that it runs on every CPU."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import randomise_batchnorms
from videomvs import cpu
from videomvs.cli import main
from videomvs.models import build_network
from videomvs.models.inference import FusedConv2d, fold_batchnorms, for_inference, resolve_precision

AMD_ZEN3 = ("AMD EPYC 7B13 64-Core Processor", {"fpu", "sse2", "avx", "avx2", "fma", "f16c"})
INTEL_SPR = ("Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz",
             {"avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_bf16", "amx_bf16", "amx_tile"})


def _simulate(monkeypatch, cpu_kind) -> cpu.CpuCapabilities:
    """Make every caller of the probe see ``cpu_kind``; oneDNN's bf16 weight packing raises on the AVX2 CPU, as
    torch does there (``mkldnn_reorder_conv2d_weight: bf16 path needs the cpu support ...``)."""
    name, flags = cpu_kind
    packed = "avx512bw" in flags
    caps = cpu.capabilities_from(name, flags, packed_bf16=packed)
    monkeypatch.setattr(cpu, "cpu_capabilities", lambda: caps)
    if not packed:
        real = torch.ops.mkldnn._reorder_convolution_weight

        def reorder(weight, *args):
            if weight.dtype == torch.bfloat16:
                raise RuntimeError("mkldnn_reorder_conv2d_weight: bf16 path needs the cpu support avx_ne_convert "
                                   "or avx512bw, avx512vl and avx512dq")
            return real(weight, *args)

        monkeypatch.setattr(torch.ops.mkldnn, "_reorder_convolution_weight", reorder)
    return caps


def test_cpuinfo_is_read(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\n"
                    "flags\t\t: fpu sse2 avx avx2 fma\n\nprocessor\t: 1\nmodel name\t: AMD EPYC 7B13\n"
                    "flags\t\t: fpu\n")
    model, flags = cpu.read_cpuinfo(str(info))
    assert model == "AMD EPYC 7B13" and {"avx2", "fma"} <= flags and "amx_bf16" not in flags
    assert cpu.read_cpuinfo(str(tmp_path / "missing")) == ("unknown", set())
    zen3 = cpu.capabilities_from(*AMD_ZEN3, packed_bf16=False)
    assert zen3.kind == "AVX2" and not zen3.native_bf16 and zen3.flags == ("avx2", "fma")
    assert "AMD EPYC" in zen3.describe() and "avx2 fma" in zen3.describe()
    spr = cpu.capabilities_from(*INTEL_SPR, packed_bf16=True)
    assert spr.kind == "AMX" and spr.native_bf16
    # the probe of this machine agrees with its own /proc/cpuinfo
    here = cpu.read_cpuinfo()[1]
    assert cpu.bf16_supported() == bool({"amx_bf16", "avx512_bf16"} & here)


def test_auto_picks_bfloat16_only_with_native_bf16(monkeypatch):
    _simulate(monkeypatch, INTEL_SPR)
    amx = resolve_precision("auto")
    assert amx.name == "bfloat16" and amx.prepared and "native bf16" in amx.reason and amx.warning is None
    assert resolve_precision("auto", "cuda").name == "float32"
    monkeypatch.undo()
    _simulate(monkeypatch, AMD_ZEN3)
    avx2 = resolve_precision("auto")
    assert avx2.name == "float32" and avx2.prepared and avx2.dtype == torch.float32
    assert "no native bf16" in avx2.reason and "AMD EPYC" in avx2.reason
    explicit = resolve_precision("bfloat16")
    assert explicit.warning is not None and "amx_bf16 or avx512_bf16" in explicit.warning
    assert "--dtype auto picks float32" in explicit.warning
    exact = resolve_precision("float32-exact")
    assert exact.dtype == torch.float32 and not exact.prepared
    assert resolve_precision(torch.float32).name == "float32" and resolve_precision(torch.float64).name == "float64"
    with pytest.raises(ValueError, match="unknown dtype"):
        resolve_precision("float16")


def test_training_and_adaptation_ask_the_same_probe(monkeypatch):
    from videomvs.adapt import amp_dtype_for
    from videomvs.train.distributed import describe_amp as _amp_text, resolve_amp

    cpu_device = torch.device("cpu")
    _simulate(monkeypatch, AMD_ZEN3)
    assert resolve_amp("auto", cpu_device) == (None, False) and amp_dtype_for("auto", cpu_device) is None
    text = _amp_text("auto", None, cpu_device)
    assert text.startswith("off (--amp auto: this CPU has no native bf16") and "AMD EPYC" in text
    assert "emulated" in _amp_text("bf16", torch.bfloat16, cpu_device)
    monkeypatch.undo()
    _simulate(monkeypatch, INTEL_SPR)
    assert resolve_amp("auto", cpu_device) == (torch.bfloat16, False)
    assert amp_dtype_for("auto", cpu_device) == torch.bfloat16
    assert "native bf16 (AMX" in _amp_text("auto", torch.bfloat16, cpu_device)


def test_lite0_blocks_fold_and_fuse():
    """EfficientNet-Lite0's BatchNorms (outside nn.Sequential, declared in FOLD_CHAINS) fold, and its ReLU6s fuse
    into the convolutions; the float64 function is unchanged by the folding."""
    from videomvs.models.efficientnet import EfficientNetLite0Features

    torch.manual_seed(0)
    features = EfficientNetLite0Features().double().eval()
    randomise_batchnorms(features)
    x = torch.randn(1, 3, 64, 64, dtype=torch.float64)
    before = features(x)
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in features.modules())
    assert fold_batchnorms(features) == n_bn > 40
    for a, b in zip(before, features(x)):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)
    model = build_network("fusion", n_planes=8, hyper_channels=4, backbone="efficientnet-lite0").eval()
    prepared = for_inference(model, torch.float32)
    assert not any(isinstance(m, (torch.nn.BatchNorm2d, torch.nn.ReLU6)) for m in prepared.modules())
    fused = [m for m in prepared.modules() if isinstance(m, FusedConv2d)]
    assert sum(m.activation == "relu6" for m in fused) > 20 and sum(m.activation == "relu" for m in fused) > 10


def _stream(predictor, n=8, size=(64, 64), seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = [0.12 * i, 0.02 * np.sin(i), 0.0]
        p = predictor.step(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8), pose, index=i)
        if p is not None:
            out.append(p.depth_hw)
    return out


@pytest.mark.parametrize("backbone", ["mnasnet", "efficientnet-lite0"])
@pytest.mark.parametrize("network", ["pair", "fusion"])
def test_float32_fast_path_equals_the_network_as_it_is(backbone, network):
    from videomvs.online import OnlineDepthPredictor

    torch.manual_seed(0)
    model = build_network(network, n_planes=8, hyper_channels=4, backbone=backbone).eval()
    randomise_batchnorms(model)
    K = np.array([[58.0, 0, 31.5], [0, 58.0, 31.5], [0, 0, 1]])
    fast = OnlineDepthPredictor(model, K, (64, 64), network_size=(64, 64), dtype="float32")
    exact = OnlineDepthPredictor(model, K, (64, 64), network_size=(64, 64), dtype="float32-exact")
    assert fast.model is not model and exact.model is model
    a, b = _stream(fast), _stream(exact)
    assert len(a) == len(b) >= 5
    r = np.abs(np.stack(a) - np.stack(b)) / np.stack(b)
    assert r.max() < 1e-4, f"max relative difference {r.max():.3g}"


def test_bfloat16_without_native_bf16_runs_correctly_and_warns(monkeypatch, tmp_path, capsys):
    """The one test that must run on every CPU: a CPU without native bf16 and without oneDNN's bf16 packing
    (simulated AVX2 EPYC) runs ``--dtype bfloat16`` on plain bf16 convolutions — no traceback —, with one warning
    line naming the missing CPU features, close to float32; ``--dtype auto`` picks float32 there."""
    from conftest import translation_poses, write_tiny_scene
    from videomvs.online import OnlineDepthPredictor

    _simulate(monkeypatch, AMD_ZEN3)
    torch.manual_seed(0)
    model = build_network("fusion", n_planes=8, hyper_channels=4).eval()
    randomise_batchnorms(model)
    K = np.array([[58.0, 0, 31.5], [0, 58.0, 31.5], [0, 0, 1]])
    bf16 = OnlineDepthPredictor(model, K, (64, 64), network_size=(64, 64), dtype="bfloat16")
    assert bf16.precision.warning is not None
    fp32 = OnlineDepthPredictor(model, K, (64, 64), network_size=(64, 64), dtype="float32-exact")
    a, b = _stream(bf16), _stream(fp32)
    r = np.abs(np.stack(a) - np.stack(b)) / np.stack(b)
    assert np.isfinite(r).all() and np.median(r) < 0.05
    assert all(not m._packed for m in bf16.model.modules() if isinstance(m, FusedConv2d))  # nothing was packed

    scene = write_tiny_scene(tmp_path / "scene", n=8, width=64, height=48, poses=translation_poses(8))
    from videomvs.weights import save_weights

    weights = save_weights(model, tmp_path / "w.safetensors", provenance={"source": "test", "input_size": [64, 64]})
    capsys.readouterr()
    assert main(["predict", str(scene), "--out", str(tmp_path / "bf16"), "--weights", str(weights), "--dtype",
                 "bfloat16", "--no-progress"]) == 0
    out, err = capsys.readouterr()
    warnings = [line for line in err.splitlines() if line.startswith("warning: --dtype bfloat16")]
    assert len(warnings) == 1 and "amx_bf16 or avx512_bf16 missing" in warnings[0]
    recorded = json.loads((tmp_path / "bf16" / "config.json").read_text())["precision"]
    assert recorded["dtype"] == "bfloat16" and recorded["warning"] == warnings[0]
    assert recorded["cpu"]["native_bf16"] is False and recorded["cpu"]["packed_bf16"] is False
    assert main(["predict", str(scene), "--out", str(tmp_path / "auto"), "--weights", str(weights),
                 "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert "precision: float32 (auto: this CPU has no native bf16" in out and "warning" not in err
    assert json.loads((tmp_path / "auto" / "config.json").read_text())["precision"]["dtype"] == "float32"


def test_bench_columns_follow_the_cpu(monkeypatch):
    from videomvs.commands.bench import BenchConfig, _columns

    _simulate(monkeypatch, AMD_ZEN3)
    assert [c.dtype for c in _columns(BenchConfig(), None)] == ["float32-exact", "float32"]
    assert [c.dtype for c in _columns(BenchConfig(json=True), None)] == ["float32"]
    assert [c.dtype for c in _columns(BenchConfig(dtype="auto"), None)] == ["float32"]
    monkeypatch.undo()
    _simulate(monkeypatch, INTEL_SPR)
    assert [c.dtype for c in _columns(BenchConfig(), None)] == ["float32", "bfloat16"]
    assert [c.dtype for c in _columns(BenchConfig(dtype="auto"), None)] == ["bfloat16"]


def test_help_says_what_auto_picks(capsys):
    for command in ("predict", "bench", "evaluate-suite", "demo"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "auto" in text and "native bf16" in text, command
