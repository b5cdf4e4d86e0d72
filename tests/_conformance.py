"""Shared helpers of the conformance tests: official-format recipe weights and the fixture's inputs."""

from __future__ import annotations

import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
FIXTURE = SHARED / "conformance"
HOLOLENS = SHARED / "data" / "hololens-000"
VIDEOMVS = [sys.executable, "-m", "videomvs.cli"]


def _require_shared() -> None:
    """Skip (or, under VIDEOMVS_REQUIRE_SHARED=1, fail) a test that reaches for ../shared when it is absent."""
    from conftest import require_shared

    require_shared()


def build_official_weights(out: Path) -> dict[str, Path]:
    """Official-format folders from the fixture recipe, converted with ``videomvs import-official``."""
    _require_shared()
    subprocess.run([sys.executable, str(FIXTURE / "make_weights.py"), str(out)], check=True, capture_output=True)
    files = {}
    for network in ("fusion", "pair"):
        target = out / f"{network}.safetensors"
        subprocess.run(
            VIDEOMVS + ["import-official", str(out / f"{network}net"), "--network", network, "--out", str(target)],
            check=True, capture_output=True,
        )
        files[network] = target
    return files


@lru_cache(maxsize=None)
def fixture(name: str) -> dict[str, np.ndarray]:
    _require_shared()
    with np.load(FIXTURE / name) as data:
        return {k: data[k] for k in data.files}


@lru_cache(maxsize=1)
def hololens_inputs():
    """(preprocessor, image paths, float64 poses) of the HoloLens scene's first 21 frames."""
    _require_shared()
    from videomvs.data.preprocess import Preprocessor
    from videomvs.data.scene import load_scene

    scene = load_scene(HOLOLENS, check_files=False, max_frames=21)
    return Preprocessor(scene.K, scene.image_size, (320, 256)), scene


def image_tensor(i: int, dtype=torch.float32) -> torch.Tensor:
    from videomvs.data.preprocess import image_to_tensor

    pre, scene = hololens_inputs()
    return image_to_tensor(pre.image(scene.image(i))).to(dtype)


def pose_tensor(i: int, dtype=torch.float32) -> torch.Tensor:
    _, scene = hololens_inputs()
    return torch.from_numpy(scene.world_T_cam[i].astype(np.float32)).to(dtype)[None]


def rel_error(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.abs(pred.astype(np.float64) - ref) / np.abs(ref)


def max_abs_rel_to_max(x: np.ndarray, ref: np.ndarray) -> float:
    """max |x − ref| / max |ref| (the fixture's measure for intermediates)."""
    return float(np.abs(x.astype(np.float64) - ref).max() / np.abs(ref).max())
