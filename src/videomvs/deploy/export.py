"""Export the graphs of one online step to ONNX: trace, check with ``onnx.checker``, compare with PyTorch, manifest.

:func:`export_onnx` is what ``videomvs export-onnx`` runs. Every graph is traced with the TorchScript exporter
(``torch.onnx.export(..., dynamo=False)``: it needs no ``onnxscript``, traces these fixed-shape graphs in about a
second each, and its graphs run on onnxruntime to float32 rounding) at opset 17 (``LayerNormalization``; the
hidden-state warp's ``GridSample`` is standard since 16), checked with ``onnx.checker.check_model(full_check=True)``
and run once on onnxruntime against the PyTorch module on the same example inputs.
``float16`` converts the traced float32 graph: every node inside the network's modules computes in float16, the
sampling geometry between them (tap indices and weights of the cost volume, the hidden-state warp) stays float32,
and the graph's inputs and outputs stay float32.

``cost_volume`` chooses where the cost volume is computed (:data:`~videomvs.deploy.manifest.COST_VOLUME_LAYOUTS`):
``host`` (default) exports the ``encoder`` graph, which takes the cost volume the host computes with the project's
fused kernel (what the PyTorch backend runs); ``graph`` exports ``cost_encoder``, which computes it from
host-computed sampling grids of at most ``measurement_frames`` frames (docs/deployment.md: 8–20× slower on
onnxruntime's CPU provider than the fused kernel, for hosts that want every tensor operation inside ONNX).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Literal

import numpy as np
import torch
from torch import nn

from videomvs import geometry
from videomvs.deploy import require_onnx
from videomvs.deploy.graphs import (
    COST_VOLUME_NAME,
    DECODER_OUTPUTS,
    FEATURE_NAMES,
    PLANE_CHUNK,
    SKIP_NAMES,
    CostEncoderGraph,
    DecoderGraph,
    EncoderGraph,
    FeaturesGraph,
    NaiveCellGraph,
    WarpedCellGraph,
)
from videomvs.deploy.manifest import (
    COST_VOLUME_LAYOUTS,
    GraphSpec,
    Manifest,
    TensorSpec,
    sha256_file,
    write_manifest,
)
from videomvs.errors import VideomvsError
from videomvs.models import PairNet

OPSET = 17
"""Default ONNX opset (``LayerNormalization`` is standard since 17, ``GridSample`` since 16)."""
OPSETS = range(17, 21)
"""Opsets the export accepts."""
DEFAULT_MEASUREMENT_FRAMES = 2
"""M of a ``graph``-layout export when none is given (the paper's two measurement frames)."""
EXAMPLE_FRAMES = 2
"""Measurement frames of the example cost volume fed to the ``host``-layout ``encoder`` graph while exporting."""
VERIFY_TOLERANCE = 1e-4
"""Largest |onnxruntime − PyTorch| / max |PyTorch| accepted per output when an exported float32 graph is compared."""


class ExportError(VideomvsError):
    """A graph could not be exported, or the exported graph does not compute what the PyTorch module computes."""


@dataclass
class GraphCase:
    """One graph to export: its module, named example inputs (in argument order) and output names."""

    name: str
    module: nn.Module
    inputs: dict[str, torch.Tensor]
    outputs: tuple[str, ...]


def example_K(width: int, height: int) -> torch.Tensor:
    """(1, 3, 3) plausible intrinsics at the network size (the bench's), for the example inputs."""
    return torch.tensor([[[0.9 * width, 0.0, width / 2 - 0.5], [0.0, 0.9 * width, height / 2 - 0.5],
                          [0.0, 0.0, 1.0]]])


@torch.no_grad()
def graph_cases(model: PairNet, network_size: tuple[int, int], *, cost_volume: str = "host",
                measurement_frames: int | None = None) -> list[GraphCase]:
    """The graphs of ``model``'s online step with example inputs of the fixed shapes (deterministic values).

    Args:
        model: a :class:`PairNet` or :class:`FusionNet` in eval mode, float32.
        network_size: (width, height), multiples of 32.
        cost_volume: ``host`` (an ``encoder`` graph taking the cost volume) or ``graph`` (``cost_encoder``).
        measurement_frames: ``graph`` only: M, the measurement frames of ``cost_encoder``.

    Returns:
        ``features``, ``encoder`` / ``cost_encoder``, (fusion) ``cell`` and ``decoder``, in the order a step runs
        them.
    """
    width, height = network_size
    gen = torch.Generator().manual_seed(0)
    image = torch.randn(1, 3, height, width, generator=gen)
    features = model.features(image)
    if cost_volume == "host":
        encoder_case = _encoder_case(model, features, network_size, gen)
    else:
        encoder_case = _cost_encoder_case(model, features, int(measurement_frames or 0), gen)
    cases = [GraphCase("features", FeaturesGraph(model).eval(), {"image": image}, FEATURE_NAMES), encoder_case]
    *skips, bottleneck = encoder_case.module(*encoder_case.inputs.values())
    bottom = bottleneck
    if model.network_name == "fusion":
        cell_case = _cell_case(model, bottleneck, network_size, gen)
        bottom = cell_case.module(*cell_case.inputs.values())[0]
        cases.append(cell_case)
    decoder_inputs = {"image": image, **dict(zip(SKIP_NAMES, skips)), "bottom": bottom}
    cases.append(GraphCase("decoder", DecoderGraph(model).eval(), decoder_inputs, DECODER_OUTPUTS))
    return cases


def _encoder_case(model: PairNet, features: tuple[torch.Tensor, ...], network_size: tuple[int, int],
                  gen: torch.Generator) -> GraphCase:
    """The ``encoder`` graph (``host`` layout) with an example cost volume computed as the host computes it
    (``PairNet.cost_volume``: the fused kernel) from :data:`EXAMPLE_FRAMES` perturbed copies of the features, seen
    from poses 8 cm and 16 cm to the side."""
    half = features[0]
    measurement = [half + 0.1 * torch.randn(half.shape, generator=gen) for _ in range(EXAMPLE_FRAMES)]
    world_T_srcs = []
    for i in range(EXAMPLE_FRAMES):
        pose = torch.eye(4)[None].clone()
        pose[0, :3, 3] = torch.tensor([0.08 * (i + 1), 0.01, 0.0])
        world_T_srcs.append(pose)
    cost = model.cost_volume(half, measurement, torch.eye(4)[None], world_T_srcs, example_K(*network_size))
    inputs = dict(zip(FEATURE_NAMES, features))
    inputs[COST_VOLUME_NAME] = cost.contiguous()
    return GraphCase("encoder", EncoderGraph(model).eval(), inputs, (*SKIP_NAMES, "bottleneck"))


def _cost_encoder_case(model: PairNet, features: tuple[torch.Tensor, ...], measurement_frames: int,
                       gen: torch.Generator) -> GraphCase:
    """The ``cost_encoder`` graph (``graph`` layout) with example measurement features, random sampling grids
    (some positions outside the map) and equal frame weights."""
    half = features[0]
    measurement = half.repeat(measurement_frames, 1, 1, 1) + 0.1 * torch.randn(
        measurement_frames, *half.shape[1:], generator=gen)
    grids = 2.2 * torch.rand(measurement_frames, model.arch.n_planes, *half.shape[-2:], 2, generator=gen) - 1.1
    frame_weights = torch.full((measurement_frames,), 1.0 / measurement_frames)
    inputs = dict(zip(FEATURE_NAMES, features))
    inputs.update(measurement_features_half=measurement, cost_grids=grids, measurement_weights=frame_weights)
    return GraphCase("cost_encoder", CostEncoderGraph(model, PLANE_CHUNK).eval(), inputs,
                     (*SKIP_NAMES, "bottleneck"))


def _cell_case(model: PairNet, bottleneck: torch.Tensor, network_size: tuple[int, int],
               gen: torch.Generator) -> GraphCase:
    """The ``cell`` graph: warped (paper) or naive fusion, with example state, depth hypothesis and pose."""
    hidden = 0.5 * torch.randn(bottleneck.shape, generator=gen)
    cell = 0.5 * torch.randn(bottleneck.shape, generator=gen)
    inputs = {"bottleneck": bottleneck, "hidden": hidden, "cell": cell}
    if model.arch.fusion == "naive":
        return GraphCase("cell", NaiveCellGraph(model).eval(), inputs, ("hidden_next", "cell_next"))
    prev_T_cur = torch.eye(4)[None].clone()
    prev_T_cur[0, :3, 3] = torch.tensor([0.05, -0.02, 0.03])
    inputs.update(
        warp_depth=0.5 + 3.0 * torch.rand(1, 1, *bottleneck.shape[-2:], generator=gen),
        prev_T_cur=prev_T_cur,
        K_lstm=geometry.scale_intrinsics(example_K(*network_size), 1.0 / 32.0, 1.0 / 32.0),
    )
    return GraphCase("cell", WarpedCellGraph(model).eval(), inputs, ("hidden_next", "cell_next", "hidden_warped"))


def trace_graph(case: GraphCase, path: Path, opset: int) -> None:
    """``torch.onnx.export`` one graph (TorchScript tracer, fixed shapes, constants folded) to ``path``."""
    with torch.no_grad(), warnings.catch_warnings():
        # the shape checks in the networks warn that they are traced as constants (the shapes are fixed)
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(case.module.eval(), tuple(case.inputs.values()), str(path), dynamo=False,
                              opset_version=opset, input_names=list(case.inputs), output_names=list(case.outputs),
                              do_constant_folding=True)
        except Exception as exc:  # noqa: BLE001  (the exporter raises many types; name the graph)
            raise ExportError(f"exporting the {case.name} graph failed: {type(exc).__name__}: {exc}") from exc


def to_float16(path: Path) -> None:
    """Convert a float32 graph in place: nodes of the network's modules in float16, the rest (sampling geometry)
    and the graph's inputs and outputs in float32 (onnxruntime's converter, :func:`drop_float16_round_trips` so
    that the float32 parts are not rounded to float16 between them, then a topological sort)."""
    onnx = require_onnx()
    from onnxruntime.transformers.float16 import convert_float_to_float16
    from onnxruntime.transformers.onnx_model import OnnxModel

    model = onnx.load(str(path))
    # the tracer names a node by its module scope ("/encoder/block0/…"); top-level ("/Gather_3") nodes come from the
    # graph wrappers' own code: the cost volume's taps and the hidden-state warp
    geometry_nodes = [n.name for n in model.graph.node if n.name.count("/") < 2]
    converted = convert_float_to_float16(model, keep_io_types=True, node_block_list=geometry_nodes)
    drop_float16_round_trips(converted.graph)
    wrapped = OnnxModel(converted)
    wrapped.topological_sort()
    onnx.save(wrapped.model, str(path))


def drop_float16_round_trips(graph) -> int:
    """Remove the float32 → float16 → float32 casts the converter leaves between float32 parts of a graph.

    ``convert_float_to_float16(keep_io_types=True)`` casts every float32 graph input to float16 and a float32
    (blocked) node casts it back, so the sampling grids, poses and intrinsics would be rounded to float16 before the
    geometry that is meant to stay float32 (likewise a float32 output of a blocked node). Each ``Cast(to=FLOAT)`` of a
    ``Cast(to=FLOAT16)`` of a float32 tensor ``x`` is made to read ``x`` itself (a no-op cast onnxruntime removes);
    a float16 cast left without readers is deleted.

    Args:
        graph: the converted ``onnx.GraphProto``, edited in place.

    Returns:
        The number of round trips removed.
    """
    from onnx import TensorProto

    def cast_to(node) -> int | None:
        return next((a.i for a in node.attribute if a.name == "to"), None) if node.op_type == "Cast" else None

    producer = {out: node for node in graph.node for out in node.output}
    removed = 0
    for node in graph.node:
        source = producer.get(node.input[0]) if cast_to(node) == TensorProto.FLOAT else None
        if source is not None and cast_to(source) == TensorProto.FLOAT16:
            node.input[0] = source.input[0]
            removed += 1
    read = {name for node in graph.node for name in node.input} | {out.name for out in graph.output}
    unused = [n for n in graph.node if cast_to(n) == TensorProto.FLOAT16 and n.output[0] not in read]
    for node in unused:
        graph.node.remove(node)
    dropped = {n.output[0] for n in unused}
    for info in [v for v in graph.value_info if v.name in dropped]:
        graph.value_info.remove(info)
    return removed


def tensor_specs(values: Iterable) -> tuple[TensorSpec, ...]:
    """The names, shapes and numpy dtypes of a graph's ``graph.input`` / ``graph.output`` entries."""
    onnx = require_onnx()
    specs = []
    for value in values:
        tensor_type = value.type.tensor_type
        shape = tuple(int(d.dim_value) for d in tensor_type.shape.dim)
        dtype = np.dtype(onnx.helper.tensor_dtype_to_np_dtype(tensor_type.elem_type)).name
        specs.append(TensorSpec(value.name, shape, dtype))
    return tuple(specs)


def check_graph(case: GraphCase, path: Path) -> GraphSpec:
    """``onnx.checker`` (with shape inference) and the graph's interface against the case's names and shapes."""
    onnx = require_onnx()
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except Exception as exc:  # noqa: BLE001  (onnx raises ValidationError and inference errors)
        raise ExportError(f"{path}: onnx.checker rejects the {case.name} graph: {exc}") from exc
    model = onnx.load(str(path), load_external_data=False)
    inputs, outputs = tensor_specs(model.graph.input), tensor_specs(model.graph.output)
    # the tracer drops an input the graph does not use (the ConvGRU ignores `cell`): the host feeds what is listed
    expected = [(name, tuple(t.shape)) for name, t in case.inputs.items()
                if name in {spec.name for spec in inputs}]
    if [(t.name, t.shape) for t in inputs] != expected or [t.name for t in outputs] != list(case.outputs):
        raise ExportError(f"{path}: the {case.name} graph's interface is {inputs} → {[t.name for t in outputs]}, "
                          f"expected {expected} → {list(case.outputs)}")
    if any(0 in t.shape for t in outputs):  # sizes the tracer left symbolic (e.g. computed "same" padding)
        with torch.no_grad():
            shapes = [tuple(t.shape) for t in case.module(*case.inputs.values())]
        outputs = tuple(TensorSpec(t.name, shape, t.dtype) for t, shape in zip(outputs, shapes))
    return GraphSpec(file=path.name, sha256=sha256_file(path), inputs=inputs, outputs=outputs)


@torch.no_grad()
def compare_graph(case: GraphCase, path: Path, threads: int = 1) -> float:
    """Run the exported graph on onnxruntime and the module in PyTorch on the example inputs.

    Returns:
        The largest ``max |ort − torch| / max |torch|`` over the outputs.

    Raises:
        ExportError: it exceeds :data:`VERIFY_TOLERANCE`.
    """
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    got = session.run(None, {i.name: case.inputs[i.name].numpy() for i in session.get_inputs()})
    want = case.module(*case.inputs.values())
    worst = 0.0
    for name, a, b in zip(case.outputs, got, want):
        b = b.numpy()
        worst = max(worst, float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-12)))
        if worst > VERIFY_TOLERANCE:
            raise ExportError(f"{path}: output {name} of the exported {case.name} graph differs from PyTorch by "
                              f"{worst:.3g} of its largest value (> {VERIFY_TOLERANCE:g}): an exporter problem")
    return worst


def export_onnx(
    model: PairNet,
    folder: Path,
    *,
    network_size: tuple[int, int],
    weights: dict,
    cost_volume: Literal["host", "graph"] = "host",
    measurement_frames: int | None = None,
    dtype: Literal["float32", "float16"] = "float32",
    opset: int = OPSET,
    compare: bool = True,
) -> Manifest:
    """Write the graphs of ``model``'s online step and ``manifest.json`` into ``folder``.

    Args:
        model: float32 :class:`PairNet` / :class:`FusionNet` (put in eval mode).
        folder: an existing, empty folder (the command passes its temporary output folder).
        network_size: (width, height) the graphs are fixed to (multiples of 32).
        weights: the ``weights`` entry of the manifest (file name, SHA-256, provenance).
        cost_volume: ``host`` (the ``encoder`` graph takes the host's cost volume, any number of frames) or
            ``graph`` (the ``cost_encoder`` graph computes it from sampling grids).
        measurement_frames: ``graph`` only: M, the most measurement frames per keyframe (fewer are padded with
            weight 0; default :data:`DEFAULT_MEASUREMENT_FRAMES`). Must be None with ``host``.
        dtype: ``float32`` or ``float16`` (internals; inputs and outputs stay float32).
        opset: ONNX opset, 17 … 20.
        compare: run each float32 graph once on onnxruntime against PyTorch (skipped without onnxruntime).

    Returns:
        The written :class:`Manifest`.

    Raises:
        ExportError: an unknown ``cost_volume``, ``measurement_frames`` that does not fit it, an unsupported
            opset, the exporter or ``onnx.checker`` failed, or an exported graph does not match PyTorch.
        MissingDependencyError: onnx (or, for float16, onnxruntime) is not installed.
    """
    onnx = require_onnx()
    if opset not in OPSETS:
        raise ExportError(f"opset {opset} is not supported; use {OPSETS.start} … {OPSETS.stop - 1}")
    measurement_frames = _layout_frames(cost_volume, measurement_frames)
    if compare or dtype == "float16":
        from videomvs.deploy import require_onnxruntime

        require_onnxruntime()
    model = model.float().eval()
    graphs = {}
    for case in graph_cases(model, network_size, cost_volume=cost_volume, measurement_frames=measurement_frames):
        path = folder / f"{case.name}.onnx"
        trace_graph(case, path, opset)
        check_graph(case, path)
        if compare:
            compare_graph(case, path, threads=torch.get_num_threads())
        if dtype == "float16":
            to_float16(path)
        graphs[case.name] = check_graph(case, path)
    manifest = Manifest(
        network=model.network_name, arch=model.arch.to_dict(), network_size=tuple(network_size),
        cost_volume=cost_volume, measurement_frames=measurement_frames, dtype=dtype, opset=opset,
        plane_chunk=PLANE_CHUNK if cost_volume == "graph" else None,
        weights=dict(weights), exporter=_exporter_versions(onnx), graphs=graphs,
    )
    write_manifest(folder, manifest)
    return manifest


def _layout_frames(cost_volume: str, measurement_frames: int | None) -> int | None:
    """The manifest's ``measurement_frames`` for a layout: M (default 2) for ``graph``, None for ``host``.

    Raises:
        ExportError: an unknown layout, M < 1, or an M given with ``host`` (whose graphs take any number).
    """
    if cost_volume not in COST_VOLUME_LAYOUTS:
        raise ExportError(f"cost_volume must be one of {', '.join(COST_VOLUME_LAYOUTS)}, got {cost_volume!r}")
    if cost_volume == "host":
        if measurement_frames is not None:
            raise ExportError("measurement_frames is for cost_volume='graph': with 'host' the encoder graph takes "
                              "the host's cost volume of any number of frames; leave it out")
        return None
    frames = DEFAULT_MEASUREMENT_FRAMES if measurement_frames is None else int(measurement_frames)
    if frames < 1:
        raise ExportError(f"measurement_frames must be at least 1, got {frames}")
    return frames


def _exporter_versions(onnx: object) -> dict[str, str | None]:
    """Versions of the packages that made the export."""
    from videomvs.cli import version

    try:
        import onnxruntime

        ort_version = onnxruntime.__version__
    except ImportError:
        ort_version = None
    return {"videomvs": version(), "torch": torch.__version__, "onnx": getattr(onnx, "__version__", None),
            "onnxruntime": ort_version, "exporter": "torch.onnx.export(dynamo=False)"}
