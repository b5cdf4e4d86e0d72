"""Shared pieces of the robustness benchmarks (noise_test.py, loop_test.py): posed frame streams and a predictor.

Not a test and not part of the package: the benchmarks print numbers (and write a plot) for the README.
"""

from __future__ import annotations

import math
import os
import resource
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np


@dataclass
class Frame:
    """One posed RGB-D frame: uint8 RGB (H, W, 3), depth (H, W) metres (0 = none), world_T_cam (4, 4), K (3, 3)."""

    rgb: np.ndarray
    depth: np.ndarray
    world_T_cam: np.ndarray
    K_33: np.ndarray


def rss_mb() -> float:
    """Resident set size of this process now, MiB (Linux /proc), else the peak from getrusage."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic_stream(seed: int, n_frames: int, size: tuple[int, int], world: str = "procedural",
                     fps: float = 30.0) -> tuple[object, Iterator[Frame]]:
    """A synthetic scene and its frames rendered one at a time (nothing is kept)."""
    from videomvs.synthetic import SyntheticConfig, SyntheticScene

    scene = SyntheticScene(SyntheticConfig(seed=seed, world=world, n_frames=n_frames, width=size[0],
                                           height=size[1], fps=fps))

    def frames() -> Iterator[Frame]:
        for i in range(n_frames):
            rgb, depth = scene.render(i)
            yield Frame(rgb, depth, scene.world_T_cam[i], scene.K_33)

    return scene, frames()


def folder_stream(path: Path, max_frames: int | None = None) -> tuple[object, Iterator[Frame]]:
    """A scene folder (images/, depth/, poses.txt, K.txt) as a stream."""
    from videomvs.data.scene import load_scene, read_depth_m

    scene = load_scene(path, check_files=False, require_depth=True, max_frames=max_frames)

    def frames() -> Iterator[Frame]:
        for i in range(len(scene)):
            yield Frame(scene.image(i), read_depth_m(scene.depth_paths[i]), scene.world_T_cam[i], scene.K)

    return scene, frames()


def rotation(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about the unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * k + (1 - math.cos(angle_rad)) * (k @ k)


def perturb(world_T_cam: np.ndarray, rng: np.random.Generator, translation_m: float, angle_deg: float,
            *, random_magnitude: bool) -> np.ndarray:
    """``world_T_cam`` with its camera moved by a translation and turned about its centre.

    With ``random_magnitude`` the translation is Gaussian with std ``translation_m`` per axis and the angle Gaussian
    with std ``angle_deg`` about a random axis (jitter); otherwise both have exactly these sizes in random
    directions (outliers, jumps).
    """
    out = np.array(world_T_cam, dtype=np.float64, copy=True)
    if random_magnitude:
        t = rng.normal(0.0, translation_m, 3)
        angle = rng.normal(0.0, angle_deg)
    else:
        d = rng.normal(size=3)
        t = translation_m * d / np.linalg.norm(d)
        angle = angle_deg
    out[:3, :3] = rotation(rng.normal(size=3), math.radians(angle)) @ out[:3, :3]
    out[:3, 3] += t
    return out


def make_predictor(K_33: np.ndarray, image_size: tuple[int, int], weights: Path | None, dtype: str):
    """The online predictor of the public API (bundled fusion weights by default)."""
    import videomvs
    from videomvs.models.inference import torch_dtype

    return videomvs.OnlineDepthPredictor.from_weights(K_33, image_size=image_size, weights=weights,
                                                      dtype=torch_dtype(dtype))


def scored(prediction, frame: Frame) -> dict[str, float]:
    """The eight metrics of a prediction against the frame's ground truth (network-resolution prediction
    upsampled to the ground truth's size, nearest), 0.5 m minimum depth as the official evaluation."""
    from videomvs.metrics import depth_metrics

    return depth_metrics(prediction.depth_hw, frame.depth)
