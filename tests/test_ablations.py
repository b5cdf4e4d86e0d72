"""Ablation switches of the fusion network: naive vs warped fusion, ConvGRU, ConvLSTM variants 1-5."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from videomvs.models import ArchConfig, FusionNet, FusionState
from videomvs.models.convlstm import ConvGRUCell, LayerNormConvLSTMCell, build_cell
from videomvs.online import OnlineDepthPredictor
from videomvs.weights import load_weights, read_metadata, save_weights

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
FIXTURE = SHARED / "conformance"

TINY = dict(hyper_channels=4, n_planes=8)
C_CELL = 16 * TINY["hyper_channels"]
ABLATIONS = [
    pytest.param(dict(lstm_variant=v), id=f"lstm{v}") for v in (1, 2, 3, 4, 5)
] + [
    pytest.param(dict(cell="gru"), id="gru"),
    pytest.param(dict(fusion="naive"), id="naive-lstm5"),
    pytest.param(dict(fusion="naive", cell="gru"), id="naive-gru"),
    pytest.param(dict(fusion="naive", lstm_variant=2), id="naive-lstm2"),
]


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """These networks are tiny: one intra-op thread is faster and immune to a busy machine; restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(seed: int = 0, **arch) -> FusionNet:
    torch.manual_seed(seed)
    return FusionNet(**TINY, **arch).eval()


def pose(tx: float = 0.0, ty: float = 0.0, tz: float = 0.0, yaw_deg: float = 0.0, dtype=torch.float32):
    """(1, 4, 4) camera-to-world pose: rotation about +y by ``yaw_deg``, then translation."""
    a = np.deg2rad(yaw_deg)
    m = np.eye(4)
    m[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    m[:3, 3] = [tx, ty, tz]
    return torch.from_numpy(m).to(dtype)[None]


def K(dtype=torch.float32):
    return torch.tensor([[[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]]], dtype=dtype)


def images(n: int, dtype=torch.float32, seed: int = 1) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(1, 3, 64, 64, generator=g).to(dtype) for _ in range(n)]


def step0(model: FusionNet, dtype=torch.float32):
    """Keyframe 0 (image 0 at the origin) with measurement image 1 (0.1 m to the right), no state."""
    im = images(3, dtype)
    with torch.no_grad():
        return model(im[0], [im[1]], pose(0.0, dtype=dtype), [pose(0.1, dtype=dtype)], K(dtype))


def step1(model: FusionNet, state: FusionState, dtype=torch.float32, prev_pose=None, prev_depth_scale: float = 1.0):
    """Keyframe 2 (slightly moved and turned) with measurement image 1 and ``state``, whose previous pose and
    depth can be replaced (``prev_pose``) or scaled."""
    if prev_pose is not None or prev_depth_scale != 1.0:
        state = FusionState(state.hidden, state.cell, state.depth_b1hw * prev_depth_scale,
                            prev_pose if prev_pose is not None else state.world_T_cam)
    im = images(3, dtype)
    with torch.no_grad():
        return model(im[2], [im[1]], pose(0.05, 0.02, 0.03, 3.0, dtype=dtype), [pose(0.1, dtype=dtype)], K(dtype),
                     state=state)


def two_steps(model: FusionNet, dtype=torch.float32):
    out0 = step0(model, dtype)
    return out0, step1(model, out0.state, dtype)


# ---- every variant builds and runs ---------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ABLATIONS)
def test_variant_runs_in_float32_and_float64(arch):
    model = tiny(**arch)
    for dtype in (torch.float32, torch.float64):
        model = model.to(dtype)
        out0, out1 = two_steps(model, dtype)
        for out in (out0, out1):
            assert out.depth.depth_full.shape == (1, 1, 64, 64)
            assert out.depth.depth_full.dtype == dtype
            assert torch.isfinite(out.depth.depth_full).all()
            assert out.state.hidden.shape == (1, C_CELL, 2, 2) and out.state.hidden.dtype == dtype
            assert out.state.cell.shape == (1, C_CELL, 2, 2)
            assert (out.state.hidden != 0).any()
            if arch.get("cell") == "gru":
                assert torch.count_nonzero(out.state.cell) == 0  # no cell state: zeros
            else:
                assert (out.state.cell != 0).any()
        # the recurrence is used: from a zero state the cell gives another hidden state
        bottom = out1.extras["bottleneck"]
        with torch.no_grad():
            h_fresh, _ = model.cell(bottom, *model.cell.initial_state(bottom))
        assert (h_fresh - out1.state.hidden).abs().max() > 1e-6
        warped = arch.get("fusion", "warped") == "warped"
        assert ("hidden_warped" in out1.extras) == warped
        assert ("warp_depth" in out1.extras) == warped


def test_cell_types_and_variant_numbers():
    assert isinstance(tiny().cell, LayerNormConvLSTMCell) and tiny().cell.variant == 5
    for v in (1, 2, 3, 4, 5):
        assert tiny(lstm_variant=v).cell.variant == v
    assert isinstance(tiny(cell="gru").cell, ConvGRUCell)
    with pytest.raises(ValueError, match="lstm_variant"):
        ArchConfig(lstm_variant=6)
    with pytest.raises(ValueError, match="lstm_variant"):
        ArchConfig(lstm_variant="5")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="cell"):
        ArchConfig(cell="rnn")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fusion"):
        ArchConfig(fusion="forward")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="recurrent cell"):
        build_cell("rnn", 4, 4)


# ---- weights: keys and save/load -------------------------------------------------------------------------------
def test_state_dict_keys():
    base = tiny().state_dict()
    keys = set(base)
    assert sorted(k for k in keys if k.startswith("cell.")) == ["cell.conv.weight"]  # what the importer maps onto
    assert tuple(base["cell.conv.weight"].shape) == (4 * C_CELL, 2 * C_CELL, 3, 3)
    for v in (1, 2, 4):
        assert set(tiny(lstm_variant=v).state_dict()) == keys
    assert set(tiny(fusion="naive").state_dict()) == keys
    m3 = tiny(lstm_variant=3)
    assert set(m3.state_dict()) == keys | {"cell.alpha"}
    assert m3.cell.alpha.shape == () and m3.cell.alpha.requires_grad and float(m3.cell.alpha.detach()) == 1.0
    gru = tiny(cell="gru").state_dict()
    assert set(gru) == (keys - {"cell.conv.weight"}) | {"cell.conv_gates.weight", "cell.conv_candidate.weight"}
    assert tuple(gru["cell.conv_gates.weight"].shape) == (2 * C_CELL, 2 * C_CELL, 3, 3)
    assert tuple(gru["cell.conv_candidate.weight"].shape) == (C_CELL, 2 * C_CELL, 3, 3)


def test_alpha_is_learned():
    model = tiny(lstm_variant=3).train()
    im = images(2)
    out = model(im[0], [im[1]], pose(), [pose(0.1)], K())
    out.depth.depth_full.mean().backward()
    assert model.cell.alpha.grad is not None and float(model.cell.alpha.grad.abs()) > 0


@pytest.mark.parametrize("arch", ABLATIONS)
def test_weights_roundtrip_rebuilds_variant(arch, tmp_path):
    model = tiny(seed=3, **arch)
    if hasattr(model.cell, "alpha"):
        with torch.no_grad():
            model.cell.alpha.fill_(2.5)
    path = save_weights(model, tmp_path / "m.safetensors", provenance={"test": True})
    meta = read_metadata(path)
    for key, value in arch.items():
        assert meta["arch"][key] == value
    loaded = load_weights(path)
    assert isinstance(loaded, FusionNet)
    assert loaded.arch == model.arch
    assert type(loaded.cell) is type(model.cell)
    assert getattr(loaded.cell, "variant", None) == getattr(model.cell, "variant", None)
    a, b = model.state_dict(), loaded.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    g = torch.Generator().manual_seed(0)
    x, h, c = (torch.randn(1, C_CELL, 2, 3, generator=g) for _ in range(3))
    with torch.no_grad():
        for r, o in zip(model.cell(x, h, c), loaded.cell(x, h, c)):
            assert torch.equal(r, o)


def test_weights_without_ablation_fields_load_as_default(tmp_path):
    """Files written before the switches existed have no such fields: they mean the paper's configuration."""
    d = ArchConfig(**TINY).to_dict()
    for key in ("fusion", "cell", "lstm_variant"):
        d.pop(key)
    cfg = ArchConfig.from_dict(d)
    assert (cfg.fusion, cfg.cell, cfg.lstm_variant) == ("warped", "lstm", 5)


# ---- naive vs warped fusion ----------------------------------------------------------------------------------
def test_naive_fusion_ignores_previous_pose_and_depth():
    naive = tiny(fusion="naive")
    out0 = step0(naive)
    ref = step1(naive, out0.state)
    for other in (pose(0.3, -0.1, 0.2, 25.0), pose(-1.0, 0.0, 0.0, -40.0)):
        out = step1(naive, out0.state, prev_pose=other, prev_depth_scale=0.37)
        assert all(torch.equal(a, b) for a, b in zip(out.depth.sigmoids, ref.depth.sigmoids))
        assert torch.equal(out.depth.depth_full, ref.depth.depth_full)
        assert torch.equal(out.state.hidden, ref.state.hidden)
    # the naive step is the cell applied to the unwarped previous state
    bottom = ref.extras["bottleneck"]
    with torch.no_grad():
        h, c = naive.cell(bottom, out0.state.hidden, out0.state.cell)
        hidden, cell, extras = naive.fuse(bottom, out0.state, pose(5.0), K(), (64, 64),
                                          depth_hypothesis=torch.zeros(1, 1, 2, 2))
    assert torch.equal(h, ref.state.hidden) and torch.equal(c, ref.state.cell)
    assert torch.equal(hidden, h) and torch.equal(cell, c) and extras == {}


def test_warped_fusion_depends_on_previous_pose():
    warped = tiny()
    naive = tiny(fusion="naive")
    naive.load_state_dict(warped.state_dict())  # same keys, same weights
    out0 = step0(warped)
    ref = step1(warped, out0.state)
    moved = step1(warped, out0.state, prev_pose=pose(0.03, 0.0, 0.0, 8.0))
    assert (moved.extras["hidden_warped"] - ref.extras["hidden_warped"]).abs().max() > 1e-4
    assert (moved.state.hidden - ref.state.hidden).abs().max() > 1e-4
    # the prediction changes too (most visibly at 1/16, nearest to the hidden state, in this untrained network)
    assert (moved.depth.sigmoids[0] - ref.depth.sigmoids[0]).abs().max() > 1e-5
    # the warped step is the cell applied to the warped hidden state and the unwarped cell state
    with torch.no_grad():
        h, c = warped.cell(ref.extras["bottleneck"], ref.extras["hidden_warped"], out0.state.cell)
    assert torch.equal(h, ref.state.hidden) and torch.equal(c, ref.state.cell)
    assert not torch.equal(ref.extras["hidden_warped"], out0.state.hidden)
    # with the same weights and inputs the naive scheme differs from the warped one
    naive1 = step1(naive, out0.state)
    assert (naive1.state.hidden - ref.state.hidden).abs().max() > 1e-4


# ---- the cell equations against direct computations -------------------------------------------------------------
def _ln(t: torch.Tensor) -> torch.Tensor:
    mean = t.mean(dim=(-2, -1), keepdim=True)
    var = ((t - mean) ** 2).mean(dim=(-2, -1), keepdim=True)
    return (t - mean) / torch.sqrt(var + 1e-5)


def _elu(t: torch.Tensor) -> torch.Tensor:
    return torch.where(t > 0, t, torch.exp(t) - 1.0)


def _sig(t: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + torch.exp(-t))


def _conv(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.conv2d(x, w, padding=w.shape[-1] // 2)


def _random_cell_inputs(c_in=3, c_h=4, seed=7):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, c_in, 4, 5, generator=g, dtype=torch.float64)
    h = torch.randn(2, c_h, 4, 5, generator=g, dtype=torch.float64)
    c = torch.randn(2, c_h, 4, 5, generator=g, dtype=torch.float64)
    return x, h, c


def test_gru_matches_the_supplementary_equation():
    x, h, c = _random_cell_inputs()
    torch.manual_seed(0)
    cell = ConvGRUCell(3, 4, 3).double()
    w_ur = cell.conv_gates.weight.detach()
    w_o = cell.conv_candidate.weight.detach()
    xh = torch.cat([x, h], 1)
    u = _sig(_conv(xh, w_ur[:4]))
    r = _sig(_conv(xh, w_ur[4:]))
    o = _elu(_ln(_conv(torch.cat([x, h * r], 1), w_o)))
    expected = _ln(u * h + (1 - u) * o)
    with torch.no_grad():
        got_h, got_c = cell(x, h, c)
    torch.testing.assert_close(got_h, expected, rtol=0, atol=1e-10)
    assert torch.count_nonzero(got_c) == 0
    # hand check: the output is layer-normalised per channel (zero mean, unit variance over h×w)
    torch.testing.assert_close(got_h.mean((-2, -1)), torch.zeros(2, 4, dtype=torch.float64), rtol=0, atol=1e-12)
    torch.testing.assert_close(got_h.var((-2, -1), unbiased=False), torch.ones(2, 4, dtype=torch.float64),
                               rtol=0, atol=1e-4)
    # hand check: zero gate weights give u = r = 1/2 exactly
    with torch.no_grad():
        cell.conv_gates.weight.zero_()
        got_h, _ = cell(x, h, c)
    o_half = _elu(_ln(_conv(torch.cat([x, 0.5 * h], 1), w_o)))
    torch.testing.assert_close(got_h, _ln(0.5 * h + 0.5 * o_half), rtol=0, atol=1e-10)


def _textbook_lstm(x, h, c, w, act, ln_gates=False, ln_cell=False):
    """ConvLSTM with one convolution per gate (gate order i, f, o, g of the official weight)."""
    n = h.shape[1]
    xh = torch.cat([x, h], 1)
    pre = [_conv(xh, w[k * n:(k + 1) * n]) for k in range(4)]
    if ln_gates:
        pre[:3] = [_ln(p) for p in pre[:3]]
    i, f, o = (_sig(p) for p in pre[:3])
    if ln_cell:
        g = act(_ln(pre[3]))
        c_next = _ln(f * c + i * g)
    else:
        g = act(pre[3])
        c_next = f * c + i * g
    return o * act(c_next), c_next


@pytest.mark.parametrize("variant", [1, 2, 3, 4, 5])
def test_lstm_variant_matches_direct_computation(variant):
    x, h, c = _random_cell_inputs()
    torch.manual_seed(0)
    cell = LayerNormConvLSTMCell(3, 4, 3, variant=variant).double()
    alpha = 1.7
    if variant == 3:
        with torch.no_grad():
            cell.alpha.fill_(alpha)
    w = cell.conv.weight.detach()
    act = {
        1: _elu,
        2: torch.tanh,
        3: lambda t: alpha * torch.tanh(t),
        4: _elu,
        5: _elu,
    }[variant]
    exp_h, exp_c = _textbook_lstm(x, h, c, w, act, ln_gates=variant == 4, ln_cell=variant in (4, 5))
    with torch.no_grad():
        got_h, got_c = cell(x, h, c)
    torch.testing.assert_close(got_h, exp_h, rtol=0, atol=1e-10)
    torch.testing.assert_close(got_c, exp_c, rtol=0, atol=1e-10)
    if variant == 2:  # textbook bounds: |h| < 1 since o ∈ (0, 1) and tanh ∈ (−1, 1)
        assert got_h.abs().max() < 1
    if variant in (4, 5):  # the cell state is layer-normalised per channel
        torch.testing.assert_close(got_c.mean((-2, -1)), torch.zeros(2, 4, dtype=torch.float64), rtol=0, atol=1e-12)


def test_variants_differ_from_each_other():
    x, h, c = _random_cell_inputs()
    outs = []
    for v in (1, 2, 3, 4, 5):
        torch.manual_seed(0)
        cell = LayerNormConvLSTMCell(3, 4, 3, variant=v).double()
        if v == 3:
            with torch.no_grad():
                cell.alpha.fill_(2.0)
        with torch.no_grad():
            outs.append(cell(x, h, c)[0])
    for a in range(5):
        for b in range(a + 1, 5):
            assert (outs[a] - outs[b]).abs().max() > 1e-3, (a + 1, b + 1)


def _load_make_weights():
    spec = importlib.util.spec_from_file_location("_conformance_make_weights", FIXTURE / "make_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.shared
def test_default_is_variant_5_and_reproduces_the_official_cell():
    cfg = ArchConfig()
    assert (cfg.fusion, cfg.cell, cfg.lstm_variant) == ("warped", "lstm", 5)
    recipe = _load_make_weights().Recipe(str(FIXTURE))
    weight = recipe.build_arrays("fusionnet", "3_lstm_fusion")["lstm_cell.conv.weight"]
    cell = FusionNet().cell  # the paper-size default network's cell
    assert isinstance(cell, LayerNormConvLSTMCell) and cell.variant == 5
    with torch.no_grad():
        cell.conv.weight.copy_(torch.from_numpy(weight))
    with np.load(FIXTURE / "fusionnet_hololens.npz") as ref:
        bottom0, bottom1 = (torch.from_numpy(ref[f"bottleneck_{p}"])[None] for p in (0, 1))
        warped1, cell0 = torch.from_numpy(ref["hidden_warped_1"])[None], torch.from_numpy(ref["cell_0"])[None]
        expected = {k: ref[k] for k in ("hidden_0", "cell_0", "hidden_1", "cell_1")}
    with torch.no_grad():
        h0, c0 = cell(bottom0, *cell.initial_state(bottom0))
        h1, c1 = cell(bottom1, warped1, cell0)
    for name, got in (("hidden_0", h0), ("cell_0", c0), ("hidden_1", h1), ("cell_1", c1)):
        ref_arr = expected[name]
        err = np.abs(got[0].numpy().astype(np.float64) - ref_arr).max() / np.abs(ref_arr).max()
        assert err <= 1e-5, name


# ---- at inference --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", [dict(fusion="naive"), dict(cell="gru"), dict(lstm_variant=3)],
                         ids=["naive", "gru", "lstm3"])
def test_online_predictor_runs_the_ablations(arch, tmp_path):
    model = load_weights(save_weights(tiny(seed=5, **arch), tmp_path / "m.safetensors", provenance={}))
    rng = np.random.default_rng(0)
    predictor = OnlineDepthPredictor(model, K()[0].numpy().astype(np.float64), (64, 64), network_size=(64, 64),
                                     n_measurement=1)
    predictions = []
    for i in range(5):
        image = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
        p = predictor.step(image, pose(0.12 * i)[0].double().numpy(), index=i)
        if p is not None:
            predictions.append(p)
    assert len(predictions) == 4
    for p in predictions:
        assert p.depth_hw.shape == (64, 64) and np.isfinite(p.depth_hw).all()
        assert (p.depth_hw >= 0.25 - 1e-4).all() and (p.depth_hw <= 20.0 + 1e-3).all()
    assert predictor.state is not None
    if arch.get("cell") == "gru":
        assert torch.count_nonzero(predictor.state.cell) == 0
