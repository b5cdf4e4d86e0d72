"""The project's weight files: one safetensors file per model with JSON metadata.

Metadata keys (all strings, as safetensors requires): ``format`` (``"videomvs-weights/1"``), ``network``
(``"pair"`` or ``"fusion"``), ``arch`` (JSON of :class:`videomvs.models.ArchConfig`), ``provenance`` (JSON: where
the weights come from — trained by the project, imported from the official release, recipe weights…).
Loading is strict: a missing key, an unexpected key or a shape mismatch is a :class:`WeightsError` that names them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import torch

from videomvs.errors import WeightsError
from videomvs.io_utils import atomic_path
from videomvs.models import ArchConfig, PairNet, build_network

FORMAT = "videomvs-weights/1"
BUNDLED_DIR = Path(__file__).resolve().parent / "weights"


def bundled_weights(network: str) -> Path | None:
    """Path of the bundled default weights for ``network`` (``pair``/``fusion``), or None if none are bundled."""
    path = BUNDLED_DIR / f"{network}net.safetensors"
    return path if path.is_file() else None


def save_weights(
    model: PairNet,
    path: str | os.PathLike,
    *,
    provenance: Mapping[str, Any],
    dtype: torch.dtype | None = None,
) -> Path:
    """Write ``model``'s state dict (parameters and BatchNorm buffers) to a safetensors file, atomically.

    Args:
        model: a :class:`PairNet` or :class:`FusionNet`.
        path: destination ``.safetensors``.
        provenance: JSON-serialisable description of where the weights come from.
        dtype: optional floating dtype to store (e.g. ``torch.float16``); integer buffers are kept.
    Returns:
        The written path.
    """
    from safetensors.torch import save_file

    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().to("cpu")
        if dtype is not None and value.is_floating_point():
            value = value.to(dtype)
        state[key] = value.contiguous()
    metadata = {
        "format": FORMAT,
        "network": model.network_name,
        "arch": json.dumps(model.arch.to_dict()),
        "provenance": json.dumps(dict(provenance)),
    }
    path = Path(path)
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=metadata)
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata of a weights file with ``arch`` and ``provenance`` decoded from JSON."""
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
    try:
        meta["arch"] = json.loads(meta["arch"])
        meta["provenance"] = json.loads(meta["provenance"])
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{path}: metadata is not valid JSON ({exc})") from exc
    return meta


def load_state_dict_strict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``model``; any missing/unexpected key or shape mismatch raises :class:`WeightsError`."""
    own = model.state_dict()
    # torch < 1.? saved 0-dim buffers (BatchNorm num_batches_tracked) as shape (1,); torch itself accepts that
    state = {
        k: (v.reshape(()) if k in own and own[k].dim() == 0 and tuple(v.shape) == (1,) else v) for k, v in state.items()
    }
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mismatched = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {', '.join(missing[:8])}{' …' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(
            f"{len(unexpected)} unexpected keys: {', '.join(unexpected[:8])}{' …' if len(unexpected) > 8 else ''}"
        )
    if mismatched:
        problems.append(f"{len(mismatched)} shape mismatches: {'; '.join(mismatched[:8])}")
    if problems:
        raise WeightsError(f"{source} does not match the {type(model).__name__} architecture: " + " | ".join(problems))
    with torch.no_grad():
        for key, value in own.items():
            value.copy_(state[key].to(dtype=value.dtype))


def load_weights(
    path: str | os.PathLike,
    *,
    network: str | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> PairNet:
    """Build the network described by a weights file's metadata and load it strictly, in eval mode.

    Args:
        path: a ``.safetensors`` file written by :func:`save_weights`.
        network: if given, the file must hold this network (``pair``/``fusion``).
        device, dtype: where and in which floating dtype to put the model.
    """
    from safetensors.torch import load_file

    meta = read_metadata(path)
    if network is not None and meta["network"] != network:
        raise WeightsError(f"{path} holds the {meta['network']!r} network, but {network!r} was requested")
    try:
        arch = ArchConfig.from_dict(meta["arch"])
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"{path}: bad architecture metadata ({exc})") from exc
    model = build_network(meta["network"], **arch.to_dict())
    load_state_dict_strict(model, load_file(str(path)), str(path))
    model.weights_metadata = meta  # type: ignore[attr-defined]
    return model.to(device=device, dtype=dtype).eval()
