"""The weights file: one safetensors file per model, its metadata (provenance included) in the header.

Metadata keys (all strings, as safetensors requires): ``format`` (:data:`FORMAT`), ``network`` (one of
:data:`NETWORKS`), ``arch`` (JSON of :class:`videomvs.models.ArchConfig`), ``provenance`` (JSON: where the weights
come from — trained by the project, imported from the official release, recipe weights…).

Written by :func:`videomvs.weights.save_weights` (``export-weights``, ``import-official``, ``adapt``) through
:func:`write_weights_file`; read by :func:`read_metadata` (:func:`videomvs.weights.load_weights`,
``resolve_weights``). Importing this module is cheap (safetensors is imported by the functions that need it).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from videomvs.errors import WeightsError

if TYPE_CHECKING:
    import torch

FORMAT = "videomvs-weights/1"
"""The ``format`` metadata of a weights file."""
NETWORKS: tuple[str, ...] = ("pair", "fusion")
"""The network names a weights file's ``network`` metadata may hold."""


def encode_metadata(network: str, arch: Mapping[str, Any], provenance: Mapping[str, Any]) -> dict[str, str]:
    """The safetensors header metadata of a weights file.

    Args:
        network: the network name (``pair`` or ``fusion``).
        arch: the architecture as a dict (``ArchConfig.to_dict()``).
        provenance: JSON-serialisable description of where the weights come from.

    Returns:
        ``format``, ``network``, ``arch`` (JSON) and ``provenance`` (JSON), all strings.
    """
    return {
        "format": FORMAT,
        "network": network,
        "arch": json.dumps(dict(arch)),
        "provenance": json.dumps(dict(provenance)),
    }


def write_weights_file(
    path: str | os.PathLike,
    state: Mapping[str, torch.Tensor],
    *,
    network: str,
    arch: Mapping[str, Any],
    provenance: Mapping[str, Any],
) -> Path:
    """Write a weights file atomically: the tensors and the metadata of :func:`encode_metadata`.

    Args:
        path: destination ``.safetensors``.
        state: the tensors to store (on the CPU, contiguous).
        network, arch, provenance: the metadata, as :func:`encode_metadata`.

    Returns:
        The written path.
    """
    from safetensors.torch import save_file

    from videomvs.io_utils import atomic_path

    metadata = encode_metadata(network, arch, provenance)
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file(dict(state), str(tmp), metadata=metadata)
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a weights file with ``arch`` and ``provenance`` decoded from JSON.

    Args:
        path: the ``.safetensors`` file.

    Returns:
        The metadata dict (``format``, ``network``, ``arch``, ``provenance``, and any other keys as stored).

    Raises:
        WeightsError: no such file, not a safetensors file, a wrong ``format`` or ``network``, a missing key, or
            ``arch``/``provenance`` that is not JSON.
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = dict(fh.metadata() or {})
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise WeightsError(f"{path}: not a readable safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise WeightsError(f"{path}: metadata 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    for key in ("network", "arch", "provenance"):
        if key not in meta:
            raise WeightsError(f"{path}: metadata lacks {key!r}")
    if meta["network"] not in NETWORKS:
        raise WeightsError(
            f"{path}: metadata 'network' is {meta['network']!r}, expected one of {', '.join(map(repr, NETWORKS))}"
        )
    try:
        meta["arch"] = json.loads(meta["arch"])
        meta["provenance"] = json.loads(meta["provenance"])
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{path}: metadata is not valid JSON ({exc})") from exc
    return meta
