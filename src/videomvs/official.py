"""Importer for the OFFICIAL DeepVideoMVS weight folders.

The official release stores one ``torch.save``d ``OrderedDict`` per module in ``dvmvs/fusionnet/weights/``
(``0_feature_extractor``, ``1_feature_pyramid``, ``2_encoder``, ``3_lstm_fusion``, ``4_decoder``) and
``dvmvs/pairnet/weights/`` (``0_…``, ``1_…``, ``2_encoder``, ``3_decoder``). The files are legacy (non-zip) torch 1.5
containers with CUDA storages and torchvision-0.6 FPN key names. They are read with
``torch.load(weights_only=True, map_location="cpu")`` — never an unrestricted unpickler — and found **by name**
(the official scripts take them by position in a sorted listing, which breaks when the folder holds anything else).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Mapping

import torch

from videomvs.errors import WeightsError
from videomvs.models import PairNet, build_network
from videomvs.weights import load_state_dict_strict

OFFICIAL_FILES: dict[str, tuple[str, ...]] = {
    "fusion": ("0_feature_extractor", "1_feature_pyramid", "2_encoder", "3_lstm_fusion", "4_decoder"),
    "pair": ("0_feature_extractor", "1_feature_pyramid", "2_encoder", "3_decoder"),
}

# (official key regex, project key template) per module file kind
_RULES: dict[str, list[tuple[str, str]]] = {
    "feature_extractor": [(r"^(layer[1-5]\..*)$", r"feature_extractor.\1")],
    "feature_pyramid": [
        (r"^fpn\.(inner_blocks|layer_blocks)\.(\d+)\.0\.(weight|bias)$", r"feature_pyramid.\1.\2.\3"),  # new names
        (r"^fpn\.(inner_blocks|layer_blocks)\.(\d+)\.(weight|bias)$", r"feature_pyramid.\1.\2.\3"),  # torchvision 0.6
    ],
    "encoder": [
        (r"^aggregator(\d)\.(.*)$", r"encoder.aggregator\1.\2"),
        (r"^encoder_block(\d)\.down_convolution\.down_conv\.(.*)$", r"encoder.block\1.down.\2"),
        (r"^encoder_block(\d)\.standard_convolution\.(conv[12])\.(.*)$", r"encoder.block\1.\2.\3"),
    ],
    "lstm_fusion": [(r"^lstm_cell\.conv\.weight$", r"cell.conv.weight")],
    "decoder": [
        (r"^decoder_block(\d)\.up_convolution\.conv\.(.*)$", r"decoder.block\1.up_conv.\2"),
        (r"^decoder_block(\d)\.convolution([12])\.(.*)$", r"decoder.block\1.conv\2.\3"),
        (r"^refine\.(.*)$", r"decoder.refine.\1"),
        (r"^depth_layer_(one_sixteen|one_eight|quarter|half|full)\.0\.(weight|bias)$", r"decoder.head_\1.0.\2"),
    ],
}


def _kind(file_name: str) -> str:
    return file_name.split("_", 1)[1]


def map_official_key(file_name: str, key: str) -> str:
    """Project state-dict key of an official key in module file ``file_name`` (e.g. ``"2_encoder"``)."""
    for pattern, template in _RULES[_kind(file_name)]:
        if re.match(pattern, key):
            return re.sub(pattern, template, key)
    raise WeightsError(f"official file {file_name}: unexpected key {key!r}")


def read_official_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read one official module file as a dict of CPU tensors (``weights_only=True``)."""
    path = Path(path)
    try:
        obj = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # unpickling errors come in several types
        raise WeightsError(
            f"{path}: cannot be read as an official weight file with torch.load(weights_only=True) ({exc})"
        ) from exc
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise WeightsError(f"{path}: expected a mapping of parameter names to tensors, got {type(obj).__name__}")
    return {str(k): v for k, v in obj.items()}


def convert_official_state(files: Mapping[str, Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Map ``{file name: official state dict}`` onto one project state dict."""
    out: dict[str, torch.Tensor] = {}
    for file_name, state in files.items():
        for key, value in state.items():
            new_key = map_official_key(file_name, key)
            if new_key in out:
                raise WeightsError(f"official file {file_name}: key {key!r} duplicates {new_key!r}")
            out[new_key] = value
    return out


def import_official(folder: str | os.PathLike, network: str) -> PairNet:
    """Build the ``network`` (``fusion``/``pair``) with the paper's architecture and load an official folder into it.

    Raises:
        WeightsError: a file is missing or unreadable, or keys/shapes do not match.
    """
    if network not in OFFICIAL_FILES:
        raise WeightsError(f"unknown network {network!r}; expected one of {sorted(OFFICIAL_FILES)}")
    folder = Path(folder)
    if not folder.is_dir():
        raise WeightsError(f"official weights folder not found: {folder}")
    missing = [name for name in OFFICIAL_FILES[network] if not (folder / name).is_file()]
    if missing:
        raise WeightsError(
            f"{folder}: missing official {network}net weight files {missing} (expected {list(OFFICIAL_FILES[network])})"
        )
    files = {name: read_official_file(folder / name) for name in OFFICIAL_FILES[network]}
    model = build_network(network)
    load_state_dict_strict(model, convert_official_state(files), f"official {network}net folder {folder}")
    return model.eval()
