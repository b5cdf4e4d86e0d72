"""The project's weight files: one safetensors file per model with JSON metadata.

The file format (metadata keys ``format``, ``network``, ``arch``, ``provenance`` and their JSON encoding) is
:mod:`videomvs.formats.weights`; :data:`FORMAT`, :data:`NETWORKS` and :func:`read_metadata` are importable from here.
Loading is strict: a missing key, an unexpected key or a shape mismatch is a :class:`WeightsError` that names them.

The module also holds the one rule that picks weights and the network input size for every entry point
(``videomvs predict``, ``bench --weights``, ``evaluate-suite``, ``demo`` and
:meth:`videomvs.OnlineDepthPredictor.from_weights`): :func:`resolve_weights` and :func:`network_input_size`.
Importing it is cheap (torch and the networks are imported by the functions that need them), so command modules
can import it at the top without slowing ``videomvs --help``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from videomvs.errors import WeightsError
from videomvs.formats.weights import FORMAT, NETWORKS, read_metadata, write_weights_file  # noqa: F401 (re-exported)

if TYPE_CHECKING:
    import torch

    from videomvs.models import PairNet

BUNDLED_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_NETWORK_SIZE: tuple[int, int] = (320, 256)
"""(width, height) network input when the weights recommend none: the paper's test size."""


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
        dtype: optional floating dtype to store (e.g. ``torch.float16``); integer buffers are kept, and so is the
            dtype of a tensor that would not survive the cast (a value outside the dtype's range, such as the
            BatchNorm running variance of a layer whose inputs are large: it would become inf and the network NaN).
    Returns:
        The written path.
    """
    import torch

    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().to("cpu")
        if dtype is not None and value.is_floating_point():
            cast = value.to(dtype)
            if bool(torch.isfinite(cast).all()) or not bool(torch.isfinite(value).all()):
                value = cast
        state[key] = value.contiguous()
    return write_weights_file(path, state, network=model.network_name, arch=model.arch.to_dict(),
                              provenance=provenance)


def load_state_dict_strict(model: torch.nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``model``; any missing/unexpected key or shape mismatch raises :class:`WeightsError`."""
    import torch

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
    dtype: torch.dtype | None = None,
) -> PairNet:
    """Build the network described by a weights file's metadata and load it strictly, in eval mode.

    Args:
        path: a ``.safetensors`` file written by :func:`save_weights`.
        network: if given, the file must hold this network (``pair``/``fusion``).
        device, dtype: where and in which floating dtype to put the model (default float32).

    Returns:
        The :class:`PairNet` or :class:`FusionNet`, with the decoded metadata as ``model.weights_metadata`` and
        the file as ``model.weights_path``.
    """
    import torch
    from safetensors.torch import load_file

    from videomvs.models import ArchConfig, build_network

    if dtype is None:
        dtype = torch.float32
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
    model.weights_path = str(path)  # type: ignore[attr-defined]  (named by later errors about the weights)
    return model.to(device=device, dtype=dtype).eval()


# ----------------------------------------------------------------------------------------------------------
def resolve_weights(weights: str | os.PathLike | None, network: str | None) -> tuple[Path, str, dict[str, Any]]:
    """Pick the weights file (explicit or bundled), read its metadata and check the network; no model is built.

    Args:
        weights: a ``.safetensors`` file, or None for the bundled weights of ``network``.
        network: ``"pair"`` / ``"fusion"``, or None: the one stored in ``weights``, else fusion.

    Returns:
        ``(path, network, metadata)`` with the metadata decoded as :func:`read_metadata` returns it.

    Raises:
        WeightsError: no bundled weights for ``network``, an unreadable file, or a file holding another network.
    """
    if network is not None and network not in NETWORKS:
        raise WeightsError(f"unknown network {network!r} (expected one of {', '.join(map(repr, NETWORKS))})")
    if weights is None:
        net = network or "fusion"
        weights = bundled_weights(net)
        if weights is None:
            raise WeightsError(f"no bundled {net}net weights in this installation; pass a weights file "
                               f"(--weights FILE.safetensors, or weights= in the Python API)")
    meta = read_metadata(weights)
    if network is not None and meta["network"] != network:
        raise WeightsError(f"{weights} holds the {meta['network']!r} network, but the {network!r} network was "
                           f"requested (--network / network=)")
    return Path(weights), meta["network"], meta


def network_input_size(meta: Mapping[str, Any]) -> tuple[int, int]:
    """The network input size for a weights file: the one rule of every entry point (see the module docstring).

    Args:
        meta: the weights' metadata (:func:`read_metadata`), or ``{}`` for weights without metadata.

    Returns:
        ``(width, height)``: ``provenance.input_size`` (the size the weights were trained at, e.g. 160×128 for
        the small bundled models) when the metadata has it, else :data:`DEFAULT_NETWORK_SIZE` (320×256).

    Raises:
        WeightsError: ``input_size`` is present but is not two positive multiples of 32.
    """
    size = (meta.get("provenance") or {}).get("input_size")
    if size is None:
        return DEFAULT_NETWORK_SIZE
    if not (
        isinstance(size, (list, tuple))
        and len(size) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and float(v).is_integer()
                and v > 0 and int(v) % 32 == 0 for v in size)
    ):
        raise WeightsError(f"weights metadata: provenance.input_size must be [width, height] in multiples of 32, "
                           f"got {size!r}")
    return int(size[0]), int(size[1])


def default_input_size(meta: Mapping[str, Any]) -> str:
    """:func:`network_input_size` as ``"WIDTHxHEIGHT"`` (the form of the commands' ``--size``)."""
    width, height = network_input_size(meta)
    return f"{width}x{height}"


def describe_weights(path: str | os.PathLike, meta: Mapping[str, Any]) -> str:
    """One line (plus an optional note line) naming a weights file, its network and its provenance."""
    prov = meta.get("provenance", {})
    source = prov.get("source") or prov.get("description") or "unknown provenance"
    details = []
    if "step" in prov:
        details.append(f"step {prov['step']}" + (f", stage {prov['stage']}" if prov.get("stage") else ""))
    if prov.get("preset"):
        details.append(f"preset {prov['preset']}")
    text = f"{path} ({meta['network']}net; {source}{'; ' + ', '.join(details) if details else ''})"
    return text + (f"\n  note: {prov['note']}" if prov.get("note") else "")
