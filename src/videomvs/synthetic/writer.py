"""Write a synthetic scene to disk in the project's scene layout (the layout of real data).

``DIR/images/NNNNN.png`` (8-bit colour; OpenCV writes BGR order as usual), ``DIR/depth/NNNNN.png`` (uint16
millimetres, 0 = no value), ``DIR/poses.txt`` (one row-major 4×4 ``world_T_cam`` per line), ``DIR/K.txt`` (3×3)
and ``DIR/synthetic.json`` (the generating configuration and, for the rooms world, the assets used with their
authors and licences). The scene is written into ``DIR.tmp-XXXX`` beside
``DIR`` and renamed to ``DIR`` only when complete, so ``DIR`` is never seen half-written.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from pathlib import Path

import torch

from videomvs import __version__
from videomvs.errors import ConfigError
from videomvs.formats.scene import DEPTH_DIR, IMAGES_DIR, metres_to_mm, number_e18, write_poses_and_K
from videomvs.io_utils import write_json_atomic, write_png_atomic
from videomvs.log import progress as progress_bar
from videomvs.synthetic.meshworld import MeshWorld
from videomvs.synthetic.world import WORLD_OPTIONS, SyntheticConfig, SyntheticScene

def scene_summary(scene: SyntheticScene) -> dict:
    """What ``synthetic.json`` records: generator, version, config, the room; for the rooms world also the room
    type, the objects and every model, texture and photo used with its author, licence and source (attribution)."""
    config = scene.config
    fields = dataclasses.asdict(config)
    for name in WORLD_OPTIONS:  # options that are off are left out: the file stays as it was before they existed
        if not fields[name]:
            del fields[name]
    out = {"generator": "videomvs.synthetic", "version": __version__, "config": fields}
    g = scene.generated
    if isinstance(g, MeshWorld):
        out.update({"room_size_m": [float(v) for v in g.bounds_max - g.bounds_min], **g.info,
                    "objects": g.objects, "credits": [dataclasses.asdict(c) for c in g.credits]})
    else:
        out.update({"room_size_m": list(g.geometry.room.size), "n_objects": len(g.geometry.objects)})
    return out


def write_scene(config: SyntheticConfig, out_dir: str | os.PathLike, *, progress: bool = True,
                device: str | torch.device = "cpu", overwrite: bool = False, cpu_threads: int | None = 1) -> Path:
    """Generate the scene of ``config`` and write it to ``out_dir``.

    Args:
        config: scene parameters.
        out_dir: destination folder; it must not exist unless ``overwrite``.
        progress: show progress (:func:`videomvs.log.progress`: a bar on a terminal, plain lines elsewhere).
        device: torch device to render on.
        overwrite: replace an existing ``out_dir`` (only after the new scene is complete).
        cpu_threads: torch threads while rendering on the CPU (None = torch's setting), see
            :func:`videomvs.synthetic.render.limit_cpu_threads`.
    Returns:
        The written folder.
    Raises:
        ConfigError: ``out_dir`` exists (and not ``overwrite``) or is not a folder, or the config is invalid.
    """
    out = Path(out_dir)
    if out.exists() and not (overwrite and out.is_dir()):
        what = "is not a folder" if not out.is_dir() else "already exists (use --overwrite to replace it)"
        raise ConfigError(f"output {out} {what}")
    config.validate()
    out.parent.mkdir(parents=True, exist_ok=True)
    scene = SyntheticScene(config, device=device, cpu_threads=cpu_threads)
    tmp = Path(tempfile.mkdtemp(prefix=f"{out.name}.tmp-", dir=out.parent))
    try:
        for frame in progress_bar(scene.frames(), total=len(scene), desc=f"synth {out.name}", unit="frame",
                                  disable=not progress):
            name = f"{frame.index:05d}.png"
            write_png_atomic(tmp / IMAGES_DIR / name, frame.image_hw3)
            write_png_atomic(tmp / DEPTH_DIR / name, metres_to_mm(frame.depth_hw))
        write_poses_and_K(tmp, scene.world_T_cam.reshape(-1, 16), scene.K_33, number_e18)
        write_json_atomic(tmp / "synthetic.json", scene_summary(scene))
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out

