"""ONNX deployment: ``videomvs export-onnx``, the onnxruntime backend against PyTorch float32 on HoloLens frames for
both bundled networks and both cost-volume layouts (``host``: the host's fused kernel + the ``encoder`` graph;
``graph``: the ``cost_encoder`` graph), the manifest round trip, bad folders and bad options (exit 2, a message, no
traceback), ``predict --backend onnxruntime`` and ``bench --backend onnxruntime`` end to end.

The graphs are exported once per module and layout, on first use (the bundled weights at their 160×128 input
size)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import write_tiny_scene
from videomvs.cli import main

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from videomvs.deploy.manifest import (  # noqa: E402  (after the importorskip)
    MANIFEST_NAME,
    Manifest,
    OnnxFolderError,
    read_manifest,
    write_manifest,
)

PARITY_FRAMES = 25
"""HoloLens frames streamed in the parity tests (16 keyframes; ≥ 10 are required)."""


LAYOUTS = [("pair", "host"), ("fusion", "host"), ("pair", "graph"), ("fusion", "graph")]
"""(network, cost-volume layout) of the parity tests."""


class Exports:
    """``videomvs export-onnx`` (in-process) of a bundled network in a cost-volume layout, exported on first use.

    ``exports["fusion"]`` is the default (``host``) layout, ``exports["fusion", "graph"]`` the other one.
    """

    def __init__(self, root: Path) -> None:
        self.root = root
        self.folders: dict[tuple[str, str], Path] = {}

    def __getitem__(self, key: str | tuple[str, str]) -> Path:
        network, layout = (key, "host") if isinstance(key, str) else key
        if (network, layout) not in self.folders:
            folder = self.root / f"{network}-{layout}"
            assert main(["export-onnx", network, "--out", str(folder), "--cost-volume", layout]) == 0
            self.folders[network, layout] = folder
        return self.folders[network, layout]


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> Exports:
    """The module's exports of the bundled networks (see :class:`Exports`)."""
    return Exports(tmp_path_factory.mktemp("onnx"))


@pytest.fixture(scope="module")
def hololens_frames(hololens_dir):
    from videomvs.data.scene import load_scene

    scene = load_scene(hololens_dir, check_files=False, max_frames=PARITY_FRAMES)
    return scene, [(scene.image(i), scene.world_T_cam[i]) for i in range(len(scene))]


def _stream(predictor, frames) -> list:
    out = []
    for i, (image, pose) in enumerate(frames):
        prediction = predictor.step(image, pose, index=i)
        if prediction is not None:
            out.append(prediction)
    return out


@pytest.fixture(scope="module")
def torch_predictions(hololens_frames) -> dict[str, list]:
    """PyTorch float32 predictions of both bundled networks on the HoloLens frames (the reference)."""
    from videomvs.online import OnlineDepthPredictor
    from videomvs.weights import bundled_weights, load_weights

    scene, frames = hololens_frames
    return {network: _stream(OnlineDepthPredictor(load_weights(bundled_weights(network)), scene.K,
                                                  scene.image_size, network_size=(160, 128), keep_outputs=True,
                                                  dtype="float32"),
                             frames)
            for network in ("pair", "fusion")}


# ---- parity ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("network", "layout"), LAYOUTS, ids=[f"{n}-{lay}" for n, lay in LAYOUTS])
def test_onnxruntime_equals_pytorch_float32_on_hololens(exports, hololens_frames, torch_predictions, network,
                                                        layout):
    from videomvs.deploy.runtime import onnx_predictor

    scene, frames = hololens_frames
    predictor = onnx_predictor(exports[network, layout], scene.K, scene.image_size, keep_outputs=True)
    got, want = _stream(predictor, frames), torch_predictions[network]
    assert len(got) == len(want) >= 10
    assert [p.index for p in got] == [p.index for p in want]
    assert [p.measurement_indices for p in got] == [p.measurement_indices for p in want]
    relative = np.concatenate([(np.abs(a.depth_hw - b.depth_hw) / b.depth_hw).ravel() for a, b in zip(got, want)])
    assert np.median(relative) <= 1e-4 and relative.max() <= 1e-3, (np.median(relative), relative.max())
    if network == "fusion":  # the host's z-buffered hypothesis takes the same decisions as the PyTorch network's
        a, b = got[-1].output, want[-1].output
        assert torch.equal(a.extras["warp_depth"] > 0, b.extras["warp_depth"] > 0)
        assert torch.allclose(a.state.hidden, b.state.hidden, rtol=1e-3, atol=1e-4)


def test_host_cost_volume_is_the_pytorch_networks(exports, monkeypatch):
    """``host`` layout: the backend's cost volume is the PyTorch network's (the fused kernel), bit for bit."""
    from videomvs.deploy.runtime import OnnxNetwork
    from videomvs.geometry import fused_cost
    from videomvs.weights import bundled_weights, load_weights

    folder = exports["fusion"]  # exported (and checked, which runs the kernel) before the calls are counted
    calls = []
    kernel = fused_cost.fused_cost_volume
    monkeypatch.setattr(fused_cost, "fused_cost_volume", lambda *a, **k: calls.append(1) or kernel(*a, **k))
    model, network = load_weights(bundled_weights("fusion")), OnnxNetwork(folder)
    gen = torch.Generator().manual_seed(2)
    ref, srcs = torch.randn(1, 32, 64, 80, generator=gen), [torch.randn(1, 32, 64, 80, generator=gen) for _ in range(3)]
    poses = [torch.eye(4)[None].clone() for _ in range(3)]
    for i, pose in enumerate(poses):
        pose[0, :3, 3] = torch.tensor([0.1 * (i + 1), -0.03, 0.02])
    K = torch.tensor([[[144.0, 0.0, 79.5], [0.0, 144.0, 63.5], [0.0, 0.0, 1.0]]])
    got = network.cost_volume(ref, srcs, torch.eye(4)[None], poses, K)  # 3 frames: any number in this layout
    want = model.cost_volume(ref, srcs, torch.eye(4)[None], poses, K)
    assert got.shape == (1, 32, 64, 80) and torch.equal(got, want) and len(calls) == 2


def test_cost_volume_graph_function_matches_grid_sample():
    """The gathered cost volume of the graph computes what the project's grid_sample cost volume computes."""
    from videomvs import geometry
    from videomvs.geometry.cost_volumes import gathered_cost_volume

    gen = torch.Generator().manual_seed(1)
    ref, srcs = torch.randn(1, 8, 12, 16, generator=gen), torch.randn(2, 8, 12, 16, generator=gen)
    world_T_ref = torch.eye(4)[None]
    world_T_srcs = [torch.eye(4)[None].clone() for _ in range(2)]
    world_T_srcs[0][0, 0, 3], world_T_srcs[1][0, 1, 3] = 0.2, -0.15
    K = torch.tensor([[[14.0, 0.0, 7.5], [0.0, 14.0, 5.5], [0.0, 0.0, 1.0]]])
    planes = geometry.depth_planes(6)
    want = geometry.cost_volume(ref, list(srcs[:, None]), world_T_ref, world_T_srcs, K, planes, method="reference")
    grids = torch.cat([geometry.plane_sweep_grid(world_T_ref, p, K, planes, 12, 16) for p in world_T_srcs])
    got = gathered_cost_volume(ref, srcs, grids, torch.full((2,), 0.5), plane_chunk=4)
    assert torch.allclose(got, want, rtol=1e-5, atol=1e-6)
    # one real frame padded to two with weight 0 gives the one-frame cost volume
    one = geometry.cost_volume(ref, [srcs[:1]], world_T_ref, world_T_srcs[:1], K, planes, method="reference")
    padded = gathered_cost_volume(ref, srcs, grids, torch.tensor([1.0, 0.0]))
    assert torch.allclose(padded, one, rtol=1e-5, atol=1e-6)


# ---- the export and its manifest ------------------------------------------------------------------------------
@pytest.mark.parametrize(("network", "layout"), LAYOUTS, ids=[f"{n}-{lay}" for n, lay in LAYOUTS])
def test_graphs_pass_the_checker_and_match_the_manifest(exports, network, layout):
    import onnx
    import onnxruntime as ort

    folder = exports[network, layout]
    manifest = read_manifest(folder)
    assert manifest.network == network and manifest.network_size == (160, 128) and manifest.cost_volume == layout
    assert manifest.depth_range == (0.25, 20.0)
    assert (manifest.measurement_frames, manifest.plane_chunk) == ((2, 4) if layout == "graph" else (None, None))
    assert manifest.weights["provenance"]["source"] and len(manifest.weights["sha256"]) == 64
    encoder = "cost_encoder" if layout == "graph" else "encoder"
    assert sorted(manifest.graphs) == sorted(["features", encoder, "decoder"]
                                             + (["cell"] if network == "fusion" else []))
    assert sorted(p.name for p in folder.glob("*.onnx")) == sorted(f"{g}.onnx" for g in manifest.graphs)
    for spec in manifest.graphs.values():
        model = onnx.load(str(folder / spec.file))
        onnx.checker.check_model(model, full_check=True)
        assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
        session = ort.InferenceSession(str(folder / spec.file), providers=["CPUExecutionProvider"])
        assert [(i.name, tuple(i.shape)) for i in session.get_inputs()] == [(t.name, t.shape) for t in spec.inputs]
    assert manifest.graphs["features"].inputs[0].shape == (1, 3, 128, 160)
    if layout == "graph":
        assert manifest.graphs["cost_encoder"].inputs[-2].shape == (2, 32, 64, 80, 2)  # M, D, H/2, W/2, 2
    else:
        assert (manifest.graphs["encoder"].inputs[-1].name, manifest.graphs["encoder"].inputs[-1].shape) == (
            "cost_volume", (1, 32, 64, 80))  # 1, D, H/2, W/2


@pytest.mark.parametrize("layout", ["host", "graph"])
def test_manifest_round_trips(exports, tmp_path, layout):
    folder = exports["fusion", layout]
    manifest = read_manifest(folder)
    assert manifest.cost_volume == layout
    text = (folder / MANIFEST_NAME).read_text(encoding="utf-8")
    assert manifest.to_dict() == json.loads(text)
    assert Manifest.from_dict(json.loads(json.dumps(manifest.to_dict()))) == manifest
    write_manifest(tmp_path, manifest)
    assert (tmp_path / MANIFEST_NAME).read_text(encoding="utf-8") == text
    assert read_manifest(tmp_path, verify_files=False) == manifest


# ---- bad folders and options ----------------------------------------------------------------------------------
def _copy(folder: Path, tmp_path: Path) -> Path:
    target = tmp_path / "graphs"
    shutil.copytree(folder, target)
    return target


def _edit_manifest(folder: Path, edit) -> None:
    path = folder / MANIFEST_NAME
    data = json.loads(path.read_text(encoding="utf-8"))
    edit(data)
    path.write_text(json.dumps(data), encoding="utf-8")


def _predict_error(capsys, scene: Path, out: Path, *args: str) -> str:
    status = main(["predict", str(scene), "--out", str(out), "--no-progress", *args])
    err = capsys.readouterr().err
    assert status == 2, err
    assert "Traceback" not in err and not out.exists()
    return err


def test_bad_folders_give_clear_errors(exports, tmp_path, capsys):
    scene = write_tiny_scene(tmp_path / "scene", n=3, width=64, height=64)
    out = tmp_path / "out"
    onnx_args = ["--backend", "onnxruntime", "--onnx"]
    assert "ONNX folder not found" in _predict_error(capsys, scene, out, *onnx_args, str(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    err = _predict_error(capsys, scene, out, *onnx_args, str(tmp_path / "empty"))
    assert "manifest.json not found" in err and "export-onnx" in err

    folder = _copy(exports["fusion"], tmp_path)
    (folder / MANIFEST_NAME).write_text('{"format": "videomvs-onnx/1", "network": ', encoding="utf-8")
    assert "manifest.json: not valid JSON (line 1" in _predict_error(capsys, scene, out, *onnx_args, str(folder))

    shutil.copy(exports["fusion"] / MANIFEST_NAME, folder / MANIFEST_NAME)
    with open(folder / "encoder.onnx", "r+b") as fh:  # truncated
        fh.truncate(1000)
    err = _predict_error(capsys, scene, out, *onnx_args, str(folder))
    assert "encoder.onnx differs from the graph that was exported" in err and "export it again" in err

    shutil.copy(exports["fusion"] / "encoder.onnx", folder / "encoder.onnx")
    _edit_manifest(folder, lambda d: d["graphs"]["features"]["inputs"][0].update(shape=[1, 3, 256, 320]))
    err = _predict_error(capsys, scene, out, *onnx_args, str(folder))
    assert "features.onnx: the graph's inputs are [('image', (1, 3, 128, 160)" in err and "(1, 3, 256, 320)" in err

    _edit_manifest(folder, lambda d: d["graphs"].pop("cell"))
    assert "missing: cell" in _predict_error(capsys, scene, out, *onnx_args, str(folder))
    _edit_manifest(folder, lambda d: d.update(format="something-else"))
    assert "'format' is 'something-else'" in _predict_error(capsys, scene, out, *onnx_args, str(folder))
    _edit_manifest(folder, lambda d: d.update(format="videomvs-onnx/1"))  # an export of the first version
    err = _predict_error(capsys, scene, out, *onnx_args, str(folder))
    assert "'format' is 'videomvs-onnx/1', an export of an earlier" in err and "export the folder again" in err


def test_options_that_do_not_fit_the_graphs_are_refused(exports, tmp_path, capsys):
    scene = write_tiny_scene(tmp_path / "scene", n=3, width=64, height=64)
    out = tmp_path / "out"
    fusion = ["--backend", "onnxruntime", "--onnx", str(exports["fusion"])]
    err = _predict_error(capsys, scene, out, *fusion, "--network", "pair")
    assert "are the fusion network, but --network pair was requested" in err
    err = _predict_error(capsys, scene, out, *fusion, "--size", "320x256")
    assert "fixed to the network size 160x128, but 320x256 was requested" in err
    graph = ["--backend", "onnxruntime", "--onnx", str(exports["fusion", "graph"])]
    err = _predict_error(capsys, scene, out, *graph, "--measurement-frames", "3")
    assert "at most 2 measurement frames (cost volume in the graph)" in err and "--cost-volume host" in err
    from videomvs.deploy.runtime import check_run_options  # the host layout takes any number of frames

    check_run_options(read_manifest(exports["fusion"]), exports["fusion"], measurement_frames=5)
    status = main(["export-onnx", "fusion", "--out", str(tmp_path / "x"), "--measurement-frames", "3"])
    assert status == 2 and "--measurement-frames is for --cost-volume graph" in capsys.readouterr().err
    from videomvs.weights import bundled_weights

    err = _predict_error(capsys, scene, out, *fusion, "--weights", str(bundled_weights("pair")))
    assert "were exported from fusionnet.safetensors" in err
    assert "--dtype bfloat16 is for the torch backend" in _predict_error(capsys, scene, out, *fusion, "--dtype",
                                                                        "bfloat16")
    assert "needs --onnx DIR" in _predict_error(capsys, scene, out, "--backend", "onnxruntime")
    assert "add --backend onnxruntime" in _predict_error(capsys, scene, out, "--onnx", str(exports["fusion"]))
    status = main(["export-onnx", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "x")])
    assert status == 2 and "weights file not found" in capsys.readouterr().err


def test_missing_onnxruntime_says_how_to_install(monkeypatch, exports):
    from videomvs.deploy.runtime import OnnxNetwork
    from videomvs.errors import MissingDependencyError

    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(MissingDependencyError, match=r"videomvs\[onnx\]"):
        OnnxNetwork(exports["pair"])


def _manifest_dict(layout: str = "host", **changes) -> dict:
    """A valid pair-network manifest object of a layout (graph files not checked), with ``changes`` applied."""
    graph = {"file": "g.onnx", "sha256": "0" * 64, "inputs": [], "outputs": []}
    encoder = "encoder" if layout == "host" else "cost_encoder"
    d = {"format": "videomvs-onnx/2", "network": "pair", "network_size": [64, 64], "cost_volume": layout,
         "measurement_frames": None if layout == "host" else 2, "dtype": "float32", "opset": 17,
         "plane_chunk": None if layout == "host" else 4,
         "arch": {"n_planes": 8, "min_depth": 0.25, "max_depth": 20.0}, "weights": {}, "exporter": {},
         "graphs": {name: dict(graph, file=f"{name}.onnx") for name in ("features", encoder, "decoder")}}
    d.update(changes)
    return d


def test_manifest_errors_name_the_file(tmp_path):
    with pytest.raises(OnnxFolderError, match="is a file"):
        (tmp_path / "f").write_text("x")
        read_manifest(tmp_path / "f")
    for layout in ("host", "graph"):
        assert Manifest.from_dict(_manifest_dict(layout)).cost_volume == layout
    d = _manifest_dict()
    del d["graphs"]
    with pytest.raises(OnnxFolderError, match="x/manifest.json: the key 'graphs' is missing"):
        Manifest.from_dict(d, "x/manifest.json")
    d = _manifest_dict()
    del d["cost_volume"]
    with pytest.raises(OnnxFolderError, match="the key 'cost_volume' is missing"):
        Manifest.from_dict(d)
    with pytest.raises(OnnxFolderError, match="'cost_volume' is 'device', expected 'host' or 'graph'"):
        Manifest.from_dict(_manifest_dict(cost_volume="device"))
    with pytest.raises(OnnxFolderError, match="'videomvs-onnx/1', an export of an earlier"):
        Manifest.from_dict(_manifest_dict("graph", format="videomvs-onnx/1"))


def test_manifest_of_the_other_layout_is_refused():
    """A manifest whose graphs or keys belong to the other cost-volume layout names what does not fit."""
    graphs = _manifest_dict("graph")["graphs"]
    with pytest.raises(OnnxFolderError, match=r"with 'cost_volume' 'host' needs the graphs features, encoder, "
                                              r"decoder; missing: encoder"):
        Manifest.from_dict(_manifest_dict("host", graphs=graphs))
    both = {**graphs, **_manifest_dict("host")["graphs"]}
    with pytest.raises(OnnxFolderError, match="lists the 'cost_encoder' graph of the 'graph' layout"):
        Manifest.from_dict(_manifest_dict("host", graphs=both))
    with pytest.raises(OnnxFolderError, match="'measurement_frames' is 2, expected null with 'cost_volume' 'host'"):
        Manifest.from_dict(_manifest_dict("host", measurement_frames=2))
    with pytest.raises(OnnxFolderError, match="'plane_chunk' is None, expected an integer ≥ 1 with 'cost_volume'"):
        Manifest.from_dict(_manifest_dict("graph", plane_chunk=None))
    with pytest.raises(OnnxFolderError, match="malformed manifest"):
        Manifest.from_dict(_manifest_dict("graph", measurement_frames=2.5))


# ---- end to end -----------------------------------------------------------------------------------------------
def test_predict_backend_onnxruntime_writes_the_pytorch_depth(exports, hololens_dir, torch_predictions, tmp_path,
                                                              capsys):
    out = tmp_path / "pred"
    assert main(["predict", str(hololens_dir), "--out", str(out), "--backend", "onnxruntime", "--onnx",
                 str(exports["pair"]), "--max-frames", str(PARITY_FRAMES), "--no-progress"]) == 0
    assert "pairnet ONNX graphs, 160x128" in capsys.readouterr().out
    with np.load(out / "predictions.npz") as data:
        depth, index = data["depth"], data["frame_index"]
    want = torch_predictions["pair"]
    assert list(index) == [p.index for p in want]
    reference = np.stack([p.depth_hw for p in want])
    assert np.abs(depth - reference).max() / reference.min() <= 1e-3
    config = json.loads((out / "config.json").read_text(encoding="utf-8"))
    assert config["backend"] == "onnxruntime" and config["onnx_manifest"]["network"] == "pair"
    assert (out / "metrics.json").is_file()


@pytest.mark.parametrize("layout", ["host", "graph"])
def test_bench_backend_onnxruntime(exports, capsys, layout):
    args = ["bench", "--backend", "onnxruntime", "--onnx", str(exports["fusion", layout]), "--keyframes", "2",
            "--warmup", "0", "--threads", "1"]
    assert main([*args, "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["backend"] == "onnxruntime" and result["dtype"] == "float32" and result["size"] == [160, 128]
    assert result["cost_volume"] == layout
    stages = ("cost_volume", "encoder") if layout == "host" else ("cost_grids", "cost_volume_encoder")
    assert {"features", *stages, "state_warp_cell", "decoder"} <= set(result["stages_ms"])
    assert main(args) == 0
    table = capsys.readouterr().out
    assert f"ort {layout} float32" in table and stages[1] in table and "end to end" in table
    assert main([*args, "--cost-volume", "both"]) == 2
    assert "have the cost volume" in capsys.readouterr().err


@pytest.mark.parametrize("arch", [{"fusion": "naive"}, {"cell": "gru"}, {"backbone": "efficientnet-lite0"}],
                         ids=["naive-fusion", "convgru", "efficientnet"])
def test_other_architectures_export_and_match(tmp_path, arch):
    """The ablation switches and the other backbone export too (the tracer drops the ConvGRU's unused `cell`
    input; EfficientNet's computed padding leaves output sizes symbolic): small random networks, 64×64."""
    from videomvs.commands.bench import _stream
    from videomvs.deploy.export import export_onnx
    from videomvs.deploy.runtime import OnnxNetwork
    from videomvs.models import build_network
    from videomvs.online import OnlineDepthPredictor

    torch.manual_seed(0)
    model = build_network("fusion", n_planes=8, hyper_channels=4, **arch).eval()
    export_onnx(model, tmp_path, network_size=(64, 64), weights={"file": "random", "sha256": None, "provenance": {}})
    K = np.array([[58.0, 0.0, 31.5], [0.0, 58.0, 31.5], [0.0, 0.0, 1.0]])
    backends = [OnlineDepthPredictor(net, K, (64, 64), network_size=(64, 64), keep_outputs=True, dtype="float32")
                for net in (model, OnnxNetwork(tmp_path))]
    count = 0
    for i, image, pose in _stream(64, 64, 6):
        want, got = (p.step(image, pose, index=i) for p in backends)
        if want is None:
            continue
        count += 1
        assert np.abs(got.depth_hw - want.depth_hw).max() <= 1e-4 * want.depth_hw.min()
        assert torch.allclose(got.output.state.hidden, want.output.state.hidden, rtol=1e-3, atol=1e-4)
    assert count >= 3


@pytest.mark.parametrize("layout", ["host", "graph"])
def test_float16_export_keeps_float32_inputs_and_outputs(tmp_path, layout):
    """``--dtype float16``: float16 weights inside, float32 at the interface, checked, and close to float32."""
    import onnx

    from videomvs.commands.bench import _stream
    from videomvs.deploy.export import drop_float16_round_trips, export_onnx
    from videomvs.deploy.runtime import OnnxNetwork
    from videomvs.models import build_network
    from videomvs.online import OnlineDepthPredictor

    torch.manual_seed(0)
    model = build_network("fusion", n_planes=8, hyper_channels=4).eval()
    manifest = export_onnx(model, tmp_path, network_size=(64, 64), cost_volume=layout, dtype="float16",
                           weights={"file": "random", "sha256": None, "provenance": {}})
    assert manifest.dtype == "float16" and manifest.cost_volume == layout
    for spec in manifest.graphs.values():
        assert {t.dtype for t in spec.inputs + spec.outputs} == {"float32"}
        graph = onnx.load(str(tmp_path / spec.file))
        assert any(init.data_type == onnx.TensorProto.FLOAT16 for init in graph.graph.initializer)
        assert drop_float16_round_trips(graph.graph) == 0  # no float32 → float16 → float32 rounding left
    geometry_inputs = {"cell": ["warp_depth", "prev_T_cur", "K_lstm"], "cost_encoder": ["cost_grids"]}
    for name, inputs in geometry_inputs.items():  # the sampling geometry reads its inputs unrounded
        if name in manifest.graphs:
            nodes = onnx.load(str(tmp_path / manifest.graphs[name].file)).graph.node
            casts = [n for n in nodes if set(n.input) & set(inputs) and n.op_type == "Cast"]
            assert all(a.i != onnx.TensorProto.FLOAT16 for n in casts for a in n.attribute if a.name == "to")
    K = np.array([[58.0, 0.0, 31.5], [0.0, 58.0, 31.5], [0.0, 0.0, 1.0]])
    backends = [OnlineDepthPredictor(net, K, (64, 64), network_size=(64, 64), dtype="float32")
                for net in (model, OnnxNetwork(tmp_path))]
    for i, image, pose in _stream(64, 64, 4):
        want, got = (p.step(image, pose, index=i) for p in backends)
        if want is not None:
            assert np.median(np.abs(got.depth_hw - want.depth_hw) / want.depth_hw) < 1e-2
