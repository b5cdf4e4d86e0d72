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


def require_onnx() -> Any:
    """Import and return the ``onnx`` module (needed to export and check graphs).

    Raises:
        MissingDependencyError: onnx is not installed; the message says how to install it.
    """
    try:
        import onnx  # noqa: PLC0415 (lazy on purpose)
    except ImportError as exc:
        raise MissingDependencyError(f"exporting ONNX graphs needs the onnx package: {INSTALL_HINT} "
                                     f"[import failed: {exc}]") from exc
    return onnx


def require_onnxruntime() -> Any:
    """Import and return the ``onnxruntime`` module (needed to run the graphs).

    Raises:
        MissingDependencyError: onnxruntime is not installed; the message says how to install it.
    """
    try:
        import onnxruntime  # noqa: PLC0415 (lazy on purpose)
    except ImportError as exc:
        raise MissingDependencyError(f"the onnxruntime backend needs the onnxruntime package: {INSTALL_HINT} "
                                     f"[import failed: {exc}]") from exc
    return onnxruntime
