"""``videomvs keyframes SCENE --measurement-frames N --out FILE``: an official-format keyframe index file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from videomvs.keyframes import KeyframeSettings


@dataclass
class KeyframesConfig:
    """Simulate the official online keyframe buffer over a scene and write its keyframe index file.

    Each line is a reference (keyframe) image name followed by its measurement frame names; a loss of
    tracking writes a line "TRACKING LOST". The format is that of the official indices/ files.
    """

    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt; depth/ optional)."""
    out: Annotated[Path, tyro.conf.arg(metavar="FILE")]
    """Output index file (written atomically)."""
    measurement_frames: Annotated[int, tyro.conf.arg(metavar="N")] = 2
    """Measurement frames per keyframe (the official files use 1, 2 or 3)."""
    buffer: tyro.conf.OmitArgPrefixes[KeyframeSettings] = field(default_factory=KeyframeSettings)
    """The keyframe buffer's settings (one definition with the library's :class:`KeyframeSettings`)."""
    check_images: bool = False
    """Also decode every image and depth file up front, catching truncated or corrupt files (373 HoloLens frames:
    about 5 s instead of 0.8 s). Without it the index needs only the poses and names (and the first image)."""
    progress: bool = True
    """Show a progress bar while --check-images decodes the files (on a terminal)."""


def run(cfg: KeyframesConfig) -> int:
    from videomvs.data.scene import load_scene
    from videomvs.errors import ConfigError
    from videomvs.formats.index_files import TRACKING_LOST_LINE, write_index_file
    from videomvs.keyframes import keyframe_lines

    if cfg.measurement_frames < 1:
        raise ConfigError(f"--measurement-frames must be at least 1, got {cfg.measurement_frames}")
    if cfg.out.exists() and cfg.out.is_dir():
        raise ConfigError(f"--out {cfg.out} is a folder; expected a file name")
    scene = load_scene(cfg.scene, check_files=cfg.check_images, progress=cfg.progress)
    lines = keyframe_lines(scene, cfg.measurement_frames, settings=cfg.buffer)
    write_index_file(cfg.out, lines)
    n_lost = sum(1 for line in lines if line == TRACKING_LOST_LINE)
    print(
        f"wrote {cfg.out}: {len(lines) - n_lost} keyframes from {len(scene)} frames"
        + (f", tracking lost {n_lost} times" if n_lost else "")
    )
    return 0
