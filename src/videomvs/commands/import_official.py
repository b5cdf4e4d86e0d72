"""``videomvs import-official DIR --network fusion|pair --out FILE.safetensors``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro


@dataclass
class ImportOfficialConfig:
    """Convert an official DeepVideoMVS weight folder (``dvmvs/<network>/weights/``) to a project weights file."""

    folder: tyro.conf.Positional[Path]
    """Folder holding 0_feature_extractor … 4_decoder (fusion) or … 3_decoder (pair)."""
    out: Path
    """Output .safetensors file."""
    network: Literal["fusion", "pair"] = "fusion"
    """Which official network the folder holds."""


def run(cfg: ImportOfficialConfig) -> int:
    from videomvs.official import OFFICIAL_FILES, import_official
    from videomvs.weights import save_weights

    model = import_official(cfg.folder, cfg.network)
    save_weights(
        model,
        cfg.out,
        provenance={
            "source": "official DeepVideoMVS weights imported by videomvs import-official",
            "folder": str(cfg.folder.resolve()),
            "files": list(OFFICIAL_FILES[cfg.network]),
        },
    )
    n = sum(v.numel() for v in model.state_dict().values())
    print(f"wrote {cfg.out} ({cfg.network}net, {n:,} values)")
    return 0
