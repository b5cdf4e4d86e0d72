"""``videomvs export-onnx WEIGHTS --out DIR``: the networks of one online step as ONNX graphs + a manifest."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.errors import ConfigError

EXPORT_OUTPUTS = ("manifest.json", "features.onnx", "encoder.onnx", "cost_encoder.onnx", "cell.onnx", "decoder.onnx")
"""Top-level names ``videomvs export-onnx`` writes into --out (replaced as a whole by each run)."""


@dataclass
class ExportOnnxConfig:
    """Export the networks of one online step as ONNX graphs for onnxruntime (docs/deployment.md).

    Writes DIR/features.onnx (image → FPN features), DIR/encoder.onnx (--cost-volume host: the encoder, taking
    the cost volume the host computes) or DIR/cost_encoder.onnx (--cost-volume graph: cost volume from
    host-computed sampling grids + encoder), DIR/cell.onnx (fusion only: hidden-state warp + ConvLSTM cell),
    DIR/decoder.onnx and DIR/manifest.json (input/output names, shapes and dtypes, the cost-volume layout, the
    depth range, the network size, the weights' provenance). The graphs have fixed shapes (--size; with
    --cost-volume graph also --measurement-frames), opset ≥ 17; each is checked with onnx.checker and compared once
    with PyTorch. Run them with `videomvs predict SCENE --backend onnxruntime --onnx DIR`. DIR is written as a
    whole through a temporary folder beside it (an interrupted export leaves it as it was).
    """

    weights: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="WEIGHTS")]]
    """Weights file (.safetensors), or `fusion` / `pair` for the bundled weights of that network."""
    out: Path
    """Output folder (created; replaced as a whole by each export)."""
    size: str | None = None
    """Network input WIDTHxHEIGHT (multiples of 32) the graphs are fixed to. Default: the input size stored in the
    weights (160x128 for the bundled ones), else 320x256."""
    cost_volume: Literal["host", "graph"] = "host"
    """Where the plane-sweep cost volume is computed. host: by the host with the project's fused kernel (the
    PyTorch backend's; the fast one), and encoder.onnx takes it as an input. graph: inside cost_encoder.onnx (a
    gather of bilinear taps + matmul, from host-computed sampling grids; 8–20× slower on onnxruntime's CPU
    provider), for hosts that want every tensor operation in ONNX (docs/deployment.md)."""
    measurement_frames: int | None = None
    """With --cost-volume graph: the most measurement frames per keyframe (default 2; fewer, e.g. at the second
    keyframe, are padded with weight 0). With host the graphs take any number: leave it out."""
    dtype: Literal["float32", "float16"] = "float32"
    """Precision inside the graphs (inputs and outputs are float32 in both). float16 keeps the sampling geometry in
    float32; onnxruntime's CPU provider runs it no faster than float32 (it is meant for GPU providers)."""
    opset: int = 17
    """ONNX opset (17 … 20)."""
    overwrite: bool = False
    """Write into a non-empty --out that no earlier export wrote (files of the same names are replaced)."""


def _weights_path(spec: str) -> tuple[Path, str, dict]:
    """The weights file of ``WEIGHTS`` (a path, or a bundled network's name), its network and metadata."""
    from videomvs.weights import NETWORKS, resolve_weights

    if spec in NETWORKS and not Path(spec).exists():
        return resolve_weights(None, spec)
    return resolve_weights(Path(spec), None)


def run(cfg: ExportOnnxConfig) -> int:
    from videomvs.config_utils import parse_network_size
    from videomvs.deploy import require_onnx, require_onnxruntime
    from videomvs.outputs import output_folder, refuse_overlap
    from videomvs.weights import default_input_size

    if cfg.cost_volume == "host" and cfg.measurement_frames is not None:
        raise ConfigError("--measurement-frames is for --cost-volume graph: with --cost-volume host (the default) "
                          "the encoder graph takes the host's cost volume of any number of measurement frames; "
                          "leave it out, or add --cost-volume graph")
    if cfg.measurement_frames is not None and cfg.measurement_frames < 1:
        raise ConfigError(f"--measurement-frames must be at least 1, got {cfg.measurement_frames}")
    if not 17 <= cfg.opset <= 20:
        raise ConfigError(f"--opset must be 17 … 20 (LayerNormalization needs 17), got {cfg.opset}")
    if cfg.size is not None:
        parse_network_size(cfg.size)
    require_onnx()
    require_onnxruntime()  # the export compares every graph with PyTorch on onnxruntime
    path, network, meta = _weights_path(cfg.weights)
    size = parse_network_size(cfg.size or default_input_size(meta))
    refuse_overlap(cfg.out, inputs=[path])
    start = time.perf_counter()
    with output_folder(cfg.out, command="export-onnx", overwrite=cfg.overwrite, outputs=EXPORT_OUTPUTS) as tmp:
        manifest = _export_into(tmp, path, meta, size, cfg)
    from videomvs.deploy.manifest import manifest_summary

    print(manifest_summary(manifest))
    files = ", ".join(spec.file for spec in manifest.graphs.values())
    print(f"wrote {cfg.out}/manifest.json, {files} in {time.perf_counter() - start:.1f} s")
    return 0


def _export_into(folder: Path, path: Path, meta: dict, size: tuple[int, int], cfg: ExportOnnxConfig):
    """Load the weights and export into ``folder``; returns the manifest."""
    from videomvs.deploy.export import export_onnx
    from videomvs.deploy.manifest import sha256_file
    from videomvs.weights import load_weights

    model = load_weights(path)
    weights = {"file": path.name, "sha256": sha256_file(path), "network": meta["network"],
               "provenance": meta["provenance"]}
    return export_onnx(model, folder, network_size=size, weights=weights, cost_volume=cfg.cost_volume,
                       measurement_frames=cfg.measurement_frames, dtype=cfg.dtype, opset=cfg.opset)
