"""Training checkpoints, RNG state capture, and initial weights (pair checkpoints, ImageNet MnasNet).

A checkpoint (``RUN/checkpoints/step_000001000.pt``, written atomically with ``torch.save``) holds everything a
bit-exact resume needs: ``model`` (state dict), ``optimizer`` and ``scaler`` states, the per-process ``rng``
states (python, numpy, torch, CUDA), the global ``step``, the stage (``stage_index``, ``stage_name``,
``stage_step``), the data-order position ``next_batch``, the best validation results so far, and the
architecture. Every value is a tensor or plain Python data, so checkpoints load with
``torch.load(weights_only=True)``. ``best_<stage>.pt`` holds only the model of the best validation of a stage.
"""

from __future__ import annotations

import json
import os
import random
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from videomvs.errors import WeightsError
from videomvs.io_utils import atomic_path

CHECKPOINT_FORMAT = "videomvs-train-checkpoint/1"
_STEP_RE = re.compile(r"^step_(\d+)\.pt$")


class CheckpointError(WeightsError):
    """A training checkpoint or run folder is missing, unreadable or does not fit."""


# ---------------------------------------------------------------------------------------------------------------
# RNG


def capture_rng() -> dict[str, Any]:
    """Python, numpy, torch (and CUDA, when initialised) RNG states as tensors and plain data."""
    py_version, py_state, py_gauss = random.getstate()
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    state: dict[str, Any] = {
        "python": [py_version, list(py_state), py_gauss],
        "numpy": {"name": np_name, "keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)), "pos": int(np_pos),
                  "has_gauss": int(np_has_gauss), "gauss": float(np_gauss)},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
    }
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Restore what :func:`capture_rng` captured."""
    version, py_state, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in py_state), gauss))
    npst = state["numpy"]
    np.random.set_state((npst["name"], npst["keys"].numpy().astype(np.uint32), int(npst["pos"]),
                         int(npst["has_gauss"]), float(npst["gauss"])))
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(list(state["cuda"]))


# ---------------------------------------------------------------------------------------------------------------
# files


def checkpoint_dir(run: str | os.PathLike) -> Path:
    """``RUN/checkpoints``."""
    return Path(run) / "checkpoints"


def step_checkpoint_path(run: str | os.PathLike, step: int) -> Path:
    """``RUN/checkpoints/step_<9 digits>.pt``."""
    return checkpoint_dir(run) / f"step_{step:09d}.pt"


def best_checkpoint_path(run: str | os.PathLike, stage: str) -> Path:
    """``RUN/checkpoints/best_<stage>.pt``."""
    return checkpoint_dir(run) / f"best_{stage}.pt"


def list_checkpoints(run: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of the numbered checkpoints of a run, oldest first."""
    folder = checkpoint_dir(run)
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _STEP_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run: str | os.PathLike) -> Path | None:
    """The newest numbered checkpoint of a run, or None."""
    found = list_checkpoints(run)
    return found[-1][1] if found else None


def prune_checkpoints(run: str | os.PathLike, keep: int) -> None:
    """Delete all but the ``keep`` newest numbered checkpoints."""
    for _, path in list_checkpoints(run)[:-keep] if keep > 0 else []:
        path.unlink(missing_ok=True)


def save_checkpoint(path: str | os.PathLike, payload: Mapping[str, Any]) -> Path:
    """``torch.save`` a checkpoint dict atomically (a crash never leaves a partial file under ``path``)."""
    path = Path(path)
    payload = dict(payload)
    payload.setdefault("format", CHECKPOINT_FORMAT)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` onto the CPU.

    Raises:
        CheckpointError: missing, unreadable, or not a videomvs training checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling raises several types
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a videomvs training checkpoint (format {CHECKPOINT_FORMAT!r})")
    for key in ("network", "arch", "model"):
        if key not in ckpt:
            raise CheckpointError(f"{path}: checkpoint lacks {key!r}")
    return ckpt


def checkpoint_arch(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    """The architecture dict stored in a checkpoint."""
    arch = ckpt["arch"]
    return json.loads(arch) if isinstance(arch, str) else dict(arch)


# ---------------------------------------------------------------------------------------------------------------
# initial weights

TORCHVISION_MNASNET_LAYERS: dict[int, str] = {
    **{i: f"layer1.{i}" for i in range(8)},
    8: "layer2.0", 9: "layer3.0", 10: "layer4.0", 11: "layer4.1", 12: "layer5.0", 13: "layer5.1",
}
"""torchvision ``mnasnet1_0().layers`` index → ``MnasNetFeatures`` module path (indices 14–16 and the classifier
are not used by DeepVideoMVS)."""


def map_torchvision_mnasnet(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A torchvision ``mnasnet1_0`` state dict (``layers.N.…``) → ``feature_extractor.…`` keys; other keys dropped."""
    out = {}
    for key, value in state.items():
        m = re.match(r"^layers\.(\d+)\.(.*)$", key)
        if m and int(m.group(1)) in TORCHVISION_MNASNET_LAYERS:
            out[f"feature_extractor.{TORCHVISION_MNASNET_LAYERS[int(m.group(1))]}.{m.group(2)}"] = value
    return out


def _read_state(path: Path) -> tuple[dict[str, torch.Tensor], str | None]:
    """(state dict, network or None) of a .safetensors weights file, a training checkpoint or a torch state dict."""
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        from videomvs.weights import read_metadata

        meta = read_metadata(path)
        return dict(load_file(str(path))), meta["network"]
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(f"{path}: cannot be read with torch.load(weights_only=True) ({exc})") from exc
    if isinstance(obj, dict) and obj.get("format") == CHECKPOINT_FORMAT:
        return dict(obj["model"]), str(obj["network"])
    if isinstance(obj, dict) and all(isinstance(v, torch.Tensor) for v in obj.values()):
        return {str(k): v for k, v in obj.items()}, None
    raise WeightsError(f"{path}: expected a state dict, a videomvs checkpoint or a .safetensors weights file")


def _copy_keys(model: torch.nn.Module, state: Mapping[str, torch.Tensor], keys: list[str], source: str) -> None:
    own = model.state_dict()
    missing = [k for k in keys if k not in state]
    mismatched = [f"{k}: {tuple(state[k].shape)} vs {tuple(own[k].shape)}" for k in keys
                  if k in state and tuple(state[k].shape) != tuple(own[k].shape)]
    if missing or mismatched:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys ({', '.join(missing[:5])}{' …' if len(missing) > 5 else ''})")
        if mismatched:
            parts.append(f"{len(mismatched)} shape mismatches ({'; '.join(mismatched[:5])})")
        raise WeightsError(f"{source} does not fit this {type(model).__name__}: " + " | ".join(parts))
    with torch.no_grad():
        for k in keys:
            own[k].copy_(state[k].to(dtype=own[k].dtype))


def load_backbone_weights(model: torch.nn.Module, path: str | os.PathLike) -> int:
    """Load MnasNet weights into ``model.feature_extractor`` from a torchvision ``mnasnet1_0`` state dict
    (``.pth``), a videomvs weights file or a training checkpoint. Returns the number of tensors loaded.

    Raises:
        WeightsError: unreadable file, or keys/shapes that do not fit.
    """
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"backbone weights not found: {path}")
    state, network = _read_state(path)
    if network is None and any(k.startswith("layers.") for k in state):
        state = map_torchvision_mnasnet(state)
    keys = [k for k in model.state_dict() if k.startswith("feature_extractor.")]
    _copy_keys(model, state, keys, str(path))
    return len(keys)


def resolve_init_path(path: str | os.PathLike) -> Path:
    """A run folder → its newest checkpoint; a file → itself."""
    path = Path(path)
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise CheckpointError(f"{path}: a folder without checkpoints/step_*.pt (expected a training run)")
        return latest
    if not path.is_file():
        raise CheckpointError(f"initial weights not found: {path}")
    return path


def load_initial_weights(model: torch.nn.Module, path: str | os.PathLike, *, include_decoder: bool = False) -> str:
    """Initialise a network from a pair or fusion network (run folder, checkpoint or weights file);
    :func:`initialise_from_state` says what is taken. Returns a one-line description of what was loaded.

    Raises:
        WeightsError: keys or shapes that do not fit (e.g. a fusion network into a pair network).
    """
    source = resolve_init_path(path)
    state, network = _read_state(source)
    return initialise_from_state(model, state, network, str(source), include_decoder=include_decoder)


def initialise_from_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], network: str | None,
                          source: str, *, include_decoder: bool = False) -> str:
    """Copy the weights of a ``network`` (``pair``/``fusion``/None = unknown) state dict into ``model``.

    A fusion network from a pair network takes the feature extractor, FPN and encoder (and the decoder with
    ``include_decoder``); from a fusion network, everything. A pair network takes everything from a pair network.
    ``source`` names the weights in messages. Returns a one-line description of what was loaded.

    Raises:
        WeightsError: keys or shapes that do not fit (e.g. a fusion network into a pair network).
    """
    from videomvs.models.networks import FusionNet

    own = list(model.state_dict())
    if not isinstance(model, FusionNet):
        if network not in ("pair", None):
            raise WeightsError(f"{source} holds a {network} network; a pair network can only start from a pair network")
        _copy_keys(model, state, own, source)
        return f"everything from {source} ({network or 'unknown'} network, {len(own)} tensors)"
    if network == "fusion":
        keys, what = own, "everything"
    else:
        prefixes = ("feature_extractor.", "feature_pyramid.", "encoder.") + (("decoder.",) if include_decoder else ())
        keys = [k for k in own if k.startswith(prefixes)]
        what = ", ".join(p.rstrip(".") for p in prefixes)
    _copy_keys(model, state, keys, source)
    return f"{what} from {source} ({network or 'unknown'} network, {len(keys)} tensors)"
