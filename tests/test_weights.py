"""Project weight files (safetensors + metadata) and the official importer's mapping and errors."""

from __future__ import annotations

import json
import subprocess
from collections import OrderedDict
from functools import lru_cache

import pytest
import torch

from _conformance import FIXTURE, VIDEOMVS
from videomvs.errors import WeightsError
from videomvs.models import build_network
from videomvs.official import OFFICIAL_FILES, import_official, map_official_key, read_official_file
from videomvs.weights import load_state_dict_strict, load_weights, read_metadata, save_weights



@lru_cache(maxsize=1)
def official_layout() -> dict:
    """The official files' layout (../shared/conformance), read when a test needs it, not at import."""
    return json.loads((FIXTURE / "official_layout.json").read_text())


@pytest.mark.shared
@pytest.mark.parametrize("network, official", [("fusion", "fusionnet"), ("pair", "pairnet")])
def test_official_layout_maps_one_to_one(network, official):
    """Every entry of every official file maps onto exactly one project key with the same shape (and vice versa)."""
    model = build_network(network)
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    mapped = {}
    files = official_layout()["networks"][official]
    assert tuple(files) == OFFICIAL_FILES[network]
    for file_name, info in files.items():
        for key, shape, _dtype in info["entries"]:
            new = map_official_key(file_name, key)
            assert new not in mapped, new
            mapped[new] = tuple(shape)
    assert set(mapped) == set(own)
    for key, shape in mapped.items():
        assert own[key] == shape or (own[key] == () and shape == (1,)), key
    n_params = sum(p.numel() for p in model.parameters())
    assert n_params == sum(f["n_parameters"] for f in files.values())


def test_new_torchvision_fpn_names_are_accepted():
    assert map_official_key("1_feature_pyramid", "fpn.inner_blocks.3.0.weight") == "feature_pyramid.inner_blocks.3.weight"
    assert map_official_key("1_feature_pyramid", "fpn.layer_blocks.0.bias") == "feature_pyramid.layer_blocks.0.bias"
    with pytest.raises(WeightsError, match="unexpected key"):
        map_official_key("2_encoder", "something.else")


@pytest.mark.shared
def test_real_official_file_reads_with_weights_only():
    state = read_official_file(FIXTURE / "official_fpn" / "1_feature_pyramid")
    assert set(state) == {k for k, _, _ in official_layout()["networks"]["fusionnet"]["1_feature_pyramid"]["entries"]}
    assert all(v.device.type == "cpu" for v in state.values())


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = build_network("fusion", hyper_channels=4, n_planes=8).eval()
    path = save_weights(model, tmp_path / "w.safetensors", provenance={"source": "test"})
    meta = read_metadata(path)
    assert meta["network"] == "fusion" and meta["arch"]["hyper_channels"] == 4 and meta["provenance"]["source"] == "test"
    loaded = load_weights(path)
    assert type(loaded) is type(model) and loaded.arch == model.arch
    for (k, a), (k2, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(a, b), k
    half = load_weights(save_weights(model, tmp_path / "h.safetensors", provenance={}, dtype=torch.float16))
    assert half.decoder.head_full[0].weight.dtype == torch.float32  # stored fp16, loaded into fp32 modules
    with pytest.raises(WeightsError, match="'fusion' network"):
        load_weights(path, network="pair")


def test_strict_loading_names_the_problems():
    model = build_network("pair", hyper_channels=4, n_planes=8)
    state = OrderedDict(model.state_dict())
    bad = OrderedDict(state)
    del bad["decoder.head_full.0.bias"]
    bad["decoder.extra.weight"] = torch.zeros(1)
    bad["encoder.aggregator0.0.weight"] = torch.zeros(1, 2, 3, 3)
    with pytest.raises(WeightsError) as info:
        load_state_dict_strict(model, bad, "bad.safetensors")
    msg = str(info.value)
    assert "bad.safetensors" in msg and "decoder.head_full.0.bias" in msg and "decoder.extra.weight" in msg
    assert "encoder.aggregator0.0.weight" in msg and "shape" in msg


def test_corrupt_and_foreign_weight_files(tmp_path):
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file at all")
    with pytest.raises(WeightsError, match="junk.safetensors"):
        read_metadata(junk)
    with pytest.raises(WeightsError, match="not found"):
        read_metadata(tmp_path / "absent.safetensors")
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(1)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(WeightsError, match="format"):
        read_metadata(tmp_path / "foreign.safetensors")


def test_importer_errors(tmp_path):
    folder = tmp_path / "weights"
    folder.mkdir()
    with pytest.raises(WeightsError, match="missing official fusionnet weight files"):
        import_official(folder, "fusion")
    for name in OFFICIAL_FILES["pair"]:
        (folder / name).write_bytes(b"\x80\x02garbage")
    with pytest.raises(WeightsError, match="0_feature_extractor"):
        import_official(folder, "pair")
    out = tmp_path / "out.safetensors"
    proc = subprocess.run(VIDEOMVS + ["import-official", str(folder), "--network", "pair", "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "0_feature_extractor" in proc.stderr
    assert not out.exists()


def test_importer_refuses_arbitrary_pickles(tmp_path):
    import pickle

    class Payload:
        def __reduce__(self):
            return (print, ("this must never run",))

    path = tmp_path / "0_feature_extractor"
    path.write_bytes(pickle.dumps({"layer1.0.weight": Payload()}))
    with pytest.raises(WeightsError, match="weights_only"):
        read_official_file(path)


def test_unknown_network_in_metadata_is_a_weights_error(tmp_path):
    """An unknown ``network`` in a file's metadata: WeightsError naming it (exit 2, no traceback), not ValueError."""
    from safetensors.torch import load_file, save_file

    from videomvs.commands.predict import resolve_weights
    from videomvs.online import OnlineDepthPredictor

    torch.manual_seed(0)
    model = build_network("pair", hyper_channels=4, n_planes=8)
    path = save_weights(model, tmp_path / "w.safetensors", provenance={"source": "test"})
    meta = read_metadata(path)
    bad = tmp_path / "triple.safetensors"
    save_file(load_file(str(path)), str(bad), metadata={
        "format": "videomvs-weights/1", "network": "triple", "arch": json.dumps(meta["arch"]),
        "provenance": json.dumps(meta["provenance"]),
    })
    for load in (read_metadata, load_weights, lambda p: resolve_weights(p, None),
                 lambda p: OnlineDepthPredictor.from_weights(torch.eye(3).numpy(), (64, 64), p)):
        with pytest.raises(WeightsError, match=r"metadata 'network' is 'triple', expected one of 'pair', 'fusion'"):
            load(bad)
    proc = subprocess.run(VIDEOMVS + ["bench", "--weights", str(bad), "--keyframes", "1"], capture_output=True,
                          text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "'triple'" in proc.stderr, proc.stderr


def test_network_input_size_is_the_one_rule():
    from videomvs.commands import predict
    from videomvs.weights import default_input_size, describe_weights, network_input_size, resolve_weights

    assert predict.resolve_weights is resolve_weights and predict.describe_weights is describe_weights
    assert predict.default_input_size is default_input_size
    assert network_input_size({"provenance": {"input_size": [160, 128]}}) == (160, 128)
    assert network_input_size({"provenance": {}}) == network_input_size({}) == (320, 256)
    for bad in ([160], [100, 128], "160x128", [160, -128], [True, 128]):
        with pytest.raises(WeightsError, match="input_size"):
            network_input_size({"provenance": {"input_size": bad}})
    with pytest.raises(WeightsError, match="unknown network 'triple'"):
        resolve_weights(None, "triple")


def test_fp16_export_keeps_tensors_that_would_overflow(tmp_path):
    """A BatchNorm fed by large inputs (a cost volume of large features) has a running variance beyond float16's
    range: stored as float16 it would become inf and every prediction NaN, so it stays float32."""
    from safetensors import safe_open

    torch.manual_seed(0)
    model = build_network("pair", hyper_channels=4, n_planes=8).eval()
    bn_name, bn = next((n, m) for n, m in model.named_modules() if isinstance(m, torch.nn.BatchNorm2d)
                       and n.startswith("encoder"))
    bn.running_var.fill_(7.7e11)
    path = save_weights(model, tmp_path / "h.safetensors", provenance={}, dtype=torch.float16)
    name = f"{bn_name}.running_var"
    with safe_open(str(path), "pt") as f:
        assert f.get_tensor(name).dtype == torch.float32
        assert f.get_tensor("decoder.head_full.0.weight").dtype == torch.float16
    loaded = load_weights(path)
    assert torch.equal(dict(loaded.state_dict())[name], bn.running_var)
    image = torch.rand(1, 3, 64, 64)
    assert all(torch.isfinite(t).all() for t in loaded.features(image))
