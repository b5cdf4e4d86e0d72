"""ONNX deployment: the networks of one online step as ONNX graphs, and an onnxruntime backend.

* :mod:`videomvs.deploy.graphs` — the fixed-shape graphs (features; encoder, taking the host's cost volume, or cost
  volume + encoder; hidden-state warp + cell; decoder) as wrappers of the network's own modules.
* :mod:`videomvs.deploy.export` — ``videomvs export-onnx``: trace them with ``torch.onnx.export``, check them with
  ``onnx.checker`` and compare them with PyTorch once, write ``manifest.json``.
* :mod:`videomvs.deploy.manifest` — the manifest (names, shapes, dtypes, depth range, network size, provenance).
* :mod:`videomvs.deploy.runtime` — :class:`~videomvs.deploy.runtime.OnnxNetwork`, the same ``features`` / ``step``
  interface as :class:`videomvs.models.PairNet` backed by onnxruntime sessions, so that
  :class:`videomvs.OnlineDepthPredictor` (keyframe buffer, fusion state, measurement feature cache) runs on it
  unchanged; the geometry between the graphs is ``videomvs.geometry``'s (with ``cost_volume: host``, the default,
  also the cost volume: the fused kernel the PyTorch backend runs).

What stays on the host and why: ``docs/deployment.md``. ``onnx`` and ``onnxruntime`` are optional (the ``onnx``
extra) and imported only here, on first use.
"""

from __future__ import annotations

from typing import Any

from videomvs.errors import MissingDependencyError

INSTALL_HINT = 'pip install "videomvs[onnx]"  (or: pip install onnx onnxruntime)'


def _require(module: str, purpose: str) -> Any:
    """Import and return ``module``, or raise MissingDependencyError saying that ``purpose`` needs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingDependencyError(f"{purpose} needs the {module} package: {INSTALL_HINT} "
                                     f"[import failed: {exc}]") from exc


def require_onnx() -> Any:
    """Import and return the ``onnx`` module (needed to export and check graphs).

    Raises:
        MissingDependencyError: onnx is not installed; the message says how to install it.
    """
    return _require("onnx", "exporting ONNX graphs")


def require_onnxruntime() -> Any:
    """Import and return the ``onnxruntime`` module (needed to run the graphs).

    Raises:
        MissingDependencyError: onnxruntime is not installed; the message says how to install it.
    """
    return _require("onnxruntime", "the onnxruntime backend")
