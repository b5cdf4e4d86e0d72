"""``videomvs synth``: generate a synthetic posed RGB-D scene in the scene layout of real data."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Literal
from pathlib import Path

from videomvs.config_utils import parse_size
from videomvs.errors import ConfigError
from videomvs.synthetic.world_registry import WorldName, get_world


@dataclass
class SynthConfig:
    """Generate a synthetic scene: images/, depth/ (uint16 mm), poses.txt (camera-to-world), K.txt."""

    out: Path
    """Output folder (must not exist unless --overwrite); written as OUT.tmp-* and renamed when complete."""
    seed: int = 0
    """Random seed: the same seed gives identical files."""
    world: WorldName = "procedural"
    """Which world (videomvs.synthetic.world_registry): procedural (analytic shapes, procedural textures) or rooms
    (furniture models and photo textures from the Debian packages that `make venv` installs)."""
    frames: int = 200
    """Number of frames."""
    size: str = "320x256"
    """Image size as WIDTHxHEIGHT."""
    objects: int | None = None
    """Number of objects in the room (0-60); default: 10-40 depending on the room size (rooms world: furniture
    pieces, default 8-40 by floor area)."""
    fps: float = 30.0
    """Frame rate (Hz) that the camera speeds refer to."""
    hfov_deg: float | None = None
    """Horizontal field of view in degrees; default: drawn in [55, 70]."""
    noise_std: float = 1.5
    """Gaussian sensor noise, standard deviation in 8-bit grey levels."""
    exposure_jitter: float = 0.0
    """Standard deviation of the slowly varying log exposure (0.1 = about ±10 %)."""
    blur_sigma: float = 0.0
    """Largest per-frame Gaussian blur in pixels (0 = sharp)."""
    world_options: tuple[Literal["clutter", "photo_surfaces", "glossy", "lighting", "handheld", "wide_fov", "sensor",
                                 "rolling_shutter"], ...] = ()
    """World options to switch on (docs/synthetic.md, "World options"); clutter, photo_surfaces, glossy and
    lighting need --world rooms."""
    device: str = "cpu"
    """Torch device to render on, e.g. cpu or cuda."""
    cpu_threads: int | None = 1
    """Torch threads while rendering on the CPU (None = torch's default); one thread stays fast when other jobs
    share the cores."""
    overwrite: bool = False
    """Replace an existing output folder (only once the new scene is complete)."""
    progress: bool = True
    """Show a progress bar."""


def run(config: SynthConfig) -> int:
    """Write the scene; prints where it went and the rendering speed. Returns 0."""
    import torch

    from videomvs.synthetic import SyntheticConfig, write_scene

    width, height = parse_size(config.size)
    if config.cpu_threads is not None and config.cpu_threads < 1:
        raise ConfigError(f"--cpu-threads must be ≥ 1 (or None), got {config.cpu_threads}")
    get_world(config.world).check_available()  # fails early, naming the packages, when the assets are missing
    if config.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {config.device}: CUDA is not available in this torch build / machine")
    try:
        torch.device(config.device)
    except RuntimeError as exc:
        raise ConfigError(f"--device {config.device!r} is not a torch device: {exc}") from None
    synthetic = SyntheticConfig(seed=config.seed, world=config.world, n_frames=config.frames, width=width,
                                height=height, n_objects=config.objects, fps=config.fps, hfov_deg=config.hfov_deg,
                                noise_std=config.noise_std, exposure_jitter=config.exposure_jitter,
                                blur_sigma=config.blur_sigma)
    if config.world_options:
        synthetic = dataclasses.replace(synthetic, **{name: True for name in config.world_options})
    start = time.perf_counter()
    out = write_scene(synthetic, config.out, progress=config.progress, device=config.device,
                      overwrite=config.overwrite, cpu_threads=config.cpu_threads)
    elapsed = time.perf_counter() - start
    print(f"wrote {config.frames} frames ({width}x{height}) to {out} in {elapsed:.1f} s")
    return 0
