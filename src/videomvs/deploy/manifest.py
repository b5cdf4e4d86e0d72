"""The manifest of an ONNX export: ``manifest.json`` beside the graphs (``docs/deployment.md``).

It says what a host needs to run the graphs without reading the project's code: the network and its
architecture (depth range, planes, the z-buffer rule), the fixed network input size, where the cost volume is
computed (``cost_volume``: ``host`` — the host computes it and the ``encoder`` graph takes it; ``graph`` — the
``cost_encoder`` graph computes it from host-computed sampling grids of at most ``measurement_frames`` frames),
every graph's file, SHA-256, input and output names, shapes and dtypes, and where the weights came from.
:func:`read_manifest` checks all of it and raises :class:`OnnxFolderError` naming the file and what was expected;
:meth:`Manifest.to_dict` / :meth:`Manifest.from_dict` round-trip exactly.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from videomvs.io_utils import sha256_file
from videomvs.errors import VideomvsError

FORMAT = "videomvs-onnx/2"
"""Value of the manifest's ``format`` key (``/2``: the ``cost_volume`` layouts; ``/1`` had only ``graph``)."""
OLD_FORMATS = ("videomvs-onnx/1",)
"""Formats of earlier exports, refused with a message that says to export again."""
MANIFEST_NAME = "manifest.json"
"""File name of the manifest inside an export folder."""
GRAPH_DTYPES = ("float32", "float16")
"""Precisions a graph's internals may have (inputs and outputs are float32 in both)."""
COST_VOLUME_LAYOUTS = ("host", "graph")
"""Where the cost volume is computed: ``host`` (the host's fused kernel; the ``encoder`` graph takes the volume) or
``graph`` (inside the ``cost_encoder`` graph, from host-computed sampling grids)."""
ENCODER_GRAPH = {"host": "encoder", "graph": "cost_encoder"}
"""Cost-volume layout → the name of the graph that runs the encoder."""
GRAPHS = {layout: {"pair": ("features", encoder, "decoder"), "fusion": ("features", encoder, "cell", "decoder")}
          for layout, encoder in ENCODER_GRAPH.items()}
"""Cost-volume layout → network → its graphs, in the order one online step runs them."""


class OnnxFolderError(VideomvsError):
    """An ONNX export folder is missing, incomplete, corrupt, or does not fit the requested run."""


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output: ``name``, fixed ``shape`` and element ``dtype`` (numpy name)."""

    name: str
    shape: tuple[int, ...]
    dtype: str

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TensorSpec:
        return cls(name=str(d["name"]), shape=tuple(int(v) for v in d["shape"]), dtype=str(d["dtype"]))


@dataclass(frozen=True)
class GraphSpec:
    """One ``.onnx`` file of the export: its name in the folder, SHA-256, inputs and outputs (in order)."""

    file: str
    sha256: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"file": self.file, "sha256": self.sha256, "inputs": [t.to_dict() for t in self.inputs],
                "outputs": [t.to_dict() for t in self.outputs]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GraphSpec:
        return cls(file=str(d["file"]), sha256=str(d["sha256"]),
                   inputs=tuple(TensorSpec.from_dict(t) for t in d["inputs"]),
                   outputs=tuple(TensorSpec.from_dict(t) for t in d["outputs"]))


@dataclass(frozen=True)
class Manifest:
    """Everything ``manifest.json`` holds (see the module docstring and ``docs/deployment.md``).

    Attributes:
        network: ``"pair"`` or ``"fusion"``; arch: the :class:`videomvs.models.ArchConfig` fields.
        network_size: (width, height) of the network input the graphs are fixed to.
        cost_volume: ``host`` or ``graph`` (:data:`COST_VOLUME_LAYOUTS`).
        measurement_frames: ``graph``: M, the most measurement frames of ``cost_encoder`` (fewer are padded with
            weight 0); ``host``: None (the ``encoder`` graph takes the cost volume of any number of frames).
        dtype: precision of the graphs' internals (``float32`` / ``float16``); inputs and outputs are float32.
        opset: the ONNX opset; plane_chunk: ``graph``: depth planes sampled at a time inside ``cost_encoder``;
            ``host``: None.
        weights: ``file`` (name), ``sha256`` and ``provenance`` of the exported weights.
        exporter: package versions and the exporter used.
        graphs: graph name → :class:`GraphSpec`.
    """

    network: str
    arch: dict[str, Any]
    network_size: tuple[int, int]
    cost_volume: str
    measurement_frames: int | None
    dtype: str
    opset: int
    plane_chunk: int | None
    weights: dict[str, Any]
    exporter: dict[str, Any]
    graphs: dict[str, GraphSpec] = field(default_factory=dict)

    @property
    def depth_range(self) -> tuple[float, float]:
        """(min_depth, max_depth) in metres: the planes' range and the bounds of the predicted depth."""
        return float(self.arch["min_depth"]), float(self.arch["max_depth"])

    @property
    def encoder_graph(self) -> str:
        """The name of the graph that runs the encoder: ``encoder`` (host layout) or ``cost_encoder`` (graph)."""
        return ENCODER_GRAPH[self.cost_volume]

    @property
    def graph_names(self) -> tuple[str, ...]:
        """The graphs of this network and layout, in the order one online step runs them."""
        return GRAPHS[self.cost_volume][self.network]

    def to_dict(self) -> dict[str, Any]:
        """The JSON object written to ``manifest.json`` (``depth_range`` and ``n_planes`` repeated for hosts)."""
        d = {"format": FORMAT, "network": self.network, "network_size": list(self.network_size),
             "cost_volume": self.cost_volume, "measurement_frames": self.measurement_frames, "dtype": self.dtype,
             "opset": self.opset,
             "depth_range": list(self.depth_range), "n_planes": int(self.arch["n_planes"]),
             "plane_chunk": self.plane_chunk, "arch": dict(self.arch), "weights": dict(self.weights),
             "exporter": dict(self.exporter)}
        d["graphs"] = {name: spec.to_dict() for name, spec in self.graphs.items()}
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = MANIFEST_NAME) -> Manifest:
        """Parse and check a manifest object.

        Raises:
            OnnxFolderError: another format, a missing or malformed key, an unknown network or dtype, missing
                graphs — the message names ``source`` and the key.
        """
        _check_format(d, source)
        try:
            manifest = cls(
                network=str(d["network"]), arch=dict(d["arch"]),
                network_size=(int(d["network_size"][0]), int(d["network_size"][1])),
                cost_volume=str(d["cost_volume"]), measurement_frames=_optional_int(d["measurement_frames"]),
                dtype=str(d["dtype"]), opset=int(d["opset"]), plane_chunk=_optional_int(d["plane_chunk"]),
                weights=dict(d["weights"]), exporter=dict(d["exporter"]),
                graphs={str(k): GraphSpec.from_dict(v) for k, v in dict(d["graphs"]).items()},
            )
        except KeyError as exc:
            raise OnnxFolderError(f"{source}: the key {exc.args[0]!r} is missing") from None
        except (TypeError, ValueError, IndexError) as exc:
            raise OnnxFolderError(f"{source}: malformed manifest ({type(exc).__name__}: {exc})") from None
        manifest._check(source)
        return manifest

    def _check(self, source: str) -> None:
        """Check the values (the keys were checked by :meth:`from_dict`).

        Raises:
            OnnxFolderError: naming ``source``, the key and what was expected.
        """
        if self.network not in GRAPHS["host"]:
            raise OnnxFolderError(f"{source}: 'network' is {self.network!r}, expected 'pair' or 'fusion'")
        if self.cost_volume not in COST_VOLUME_LAYOUTS:
            raise OnnxFolderError(f"{source}: 'cost_volume' is {self.cost_volume!r}, expected 'host' or 'graph'")
        if self.dtype not in GRAPH_DTYPES:
            raise OnnxFolderError(f"{source}: 'dtype' is {self.dtype!r}, expected one of {', '.join(GRAPH_DTYPES)}")
        self._check_graphs(source)
        width, height = self.network_size
        if width % 32 or height % 32 or min(width, height) < 32:
            raise OnnxFolderError(f"{source}: 'network_size' must be multiples of 32, got {width}x{height}")
        self._check_layout_keys(source)
        for key in ("n_planes", "min_depth", "max_depth"):
            if key not in self.arch:
                raise OnnxFolderError(f"{source}: 'arch' lacks {key!r}")

    def _check_graphs(self, source: str) -> None:
        """The graphs of the network and layout are all there, and none of the other layout's."""
        layout, other = self.cost_volume, "graph" if self.cost_volume == "host" else "host"
        needed = self.graph_names
        missing = [g for g in needed if g not in self.graphs]
        if missing:
            raise OnnxFolderError(f"{source}: the {self.network} network with 'cost_volume' {layout!r} needs the "
                                  f"graphs {', '.join(needed)}; missing: {', '.join(missing)}")
        if ENCODER_GRAPH[other] in self.graphs:
            raise OnnxFolderError(f"{source}: 'cost_volume' is {layout!r}, but the manifest lists the "
                                  f"{ENCODER_GRAPH[other]!r} graph of the {other!r} layout (graphs: "
                                  f"{', '.join(self.graphs)}); export the folder again")

    def _check_layout_keys(self, source: str) -> None:
        """``measurement_frames`` and ``plane_chunk``: integers ≥ 1 in the graph layout, null in the host layout."""
        for key in ("measurement_frames", "plane_chunk"):
            value = getattr(self, key)
            if self.cost_volume == "host" and value is not None:
                raise OnnxFolderError(f"{source}: {key!r} is {value!r}, expected null with 'cost_volume' 'host' "
                                      "(the encoder graph takes the host's cost volume)")
            if self.cost_volume == "graph" and (value is None or value < 1):
                raise OnnxFolderError(f"{source}: {key!r} is {value!r}, expected an integer ≥ 1 with "
                                      "'cost_volume' 'graph'")


def _check_format(d: Any, source: str) -> None:
    """A JSON object of :data:`FORMAT`.

    Raises:
        OnnxFolderError: not an object, an earlier format (export again), or another format.
    """
    if not isinstance(d, Mapping):
        raise OnnxFolderError(f"{source}: expected a JSON object, got {type(d).__name__}")
    found = d.get("format")
    if found in OLD_FORMATS:
        raise OnnxFolderError(f"{source}: 'format' is {found!r}, an export of an earlier `videomvs export-onnx` "
                              f"(its cost volume inside 'cost_encoder', no 'cost_volume' key); this version reads "
                              f"{FORMAT!r}: export the folder again (`videomvs export-onnx WEIGHTS --out DIR "
                              "--cost-volume graph` makes the same graphs)")
    if found != FORMAT:
        raise OnnxFolderError(f"{source}: 'format' is {found!r}, expected {FORMAT!r} (not a manifest "
                              "written by `videomvs export-onnx`, or one of another version)")


def _optional_int(value: Any) -> int | None:
    """``None`` for JSON null, else ``int(value)`` (a bool or a non-integral number is malformed).

    Raises:
        ValueError: ``value`` is not an integer.
    """
    if value is None:
        return None
    if isinstance(value, bool) or int(value) != value:
        raise ValueError(f"expected an integer or null, got {value!r}")
    return int(value)


def write_manifest(folder: str | os.PathLike, manifest: Manifest) -> Path:
    """Write ``folder/manifest.json`` atomically; returns its path."""
    from videomvs.io_utils import write_json_atomic

    path = Path(folder) / MANIFEST_NAME
    write_json_atomic(path, manifest.to_dict())
    return path


def read_manifest(folder: str | os.PathLike, *, verify_files: bool = True) -> Manifest:
    """Read and check the manifest of an export folder.

    Args:
        folder: a folder written by ``videomvs export-onnx``.
        verify_files: also check that every graph file exists and has the recorded SHA-256.

    Returns:
        The :class:`Manifest`.

    Raises:
        OnnxFolderError: no such folder, no or unreadable ``manifest.json``, invalid JSON or content, a graph file
            that is missing or differs from the one exported (truncated, replaced).
    """
    folder = Path(folder)
    hint = "export one with `videomvs export-onnx WEIGHTS --out DIR`"
    again = f"export it again with `videomvs export-onnx WEIGHTS --out {folder}`"
    if not folder.exists():
        raise OnnxFolderError(f"ONNX folder not found: {folder} ({hint})")
    if not folder.is_dir():
        raise OnnxFolderError(f"{folder} is a file; expected the folder written by `videomvs export-onnx`")
    path = folder / MANIFEST_NAME
    if not path.is_file():
        raise OnnxFolderError(f"{path} not found: {folder} is not an export of `videomvs export-onnx` ({hint})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise OnnxFolderError(f"{path}: cannot read it ({exc})") from None
    except json.JSONDecodeError as exc:
        raise OnnxFolderError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}); "
                              f"{again}") from None
    manifest = Manifest.from_dict(data, str(path))
    if verify_files:
        for name, spec in manifest.graphs.items():
            graph_path = folder / spec.file
            if Path(spec.file).name != spec.file:
                raise OnnxFolderError(f"{path}: graph {name!r} has the file {spec.file!r}; expected a plain name")
            if not graph_path.is_file():
                raise OnnxFolderError(f"{graph_path} (graph {name!r} of {path}) not found")
            if sha256_file(graph_path) != spec.sha256:
                raise OnnxFolderError(f"{graph_path} differs from the graph that was exported (its SHA-256 is not "
                                      f"the one in {path}): a truncated or replaced file; {again}")
    return manifest


def manifest_summary(manifest: Manifest) -> str:
    """One line naming an export: network, size, cost-volume layout (and measurement frames), dtype and the weights'
    provenance."""
    width, height = manifest.network_size
    prov = manifest.weights.get("provenance") or {}
    source = prov.get("source") or prov.get("description") or "unknown provenance"
    if manifest.cost_volume == "host":
        cost = "cost volume on the host"
    else:
        cost = f"cost volume in the graph, ≤ {manifest.measurement_frames} measurement frames"
    return (f"{manifest.network}net ONNX graphs, {width}x{height}, {cost}, {manifest.dtype}, opset "
            f"{manifest.opset}; weights {manifest.weights.get('file')} ({source})")


__all__ = ["COST_VOLUME_LAYOUTS", "ENCODER_GRAPH", "FORMAT", "GRAPHS", "MANIFEST_NAME", "OLD_FORMATS", "GraphSpec",
           "Manifest", "OnnxFolderError", "TensorSpec", "manifest_summary", "read_manifest", "sha256_file",
           "write_manifest"]
