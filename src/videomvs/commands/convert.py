"""``videomvs convert FORMAT SRC --out DIR``: convert a dataset or a capture into the scene layout.

See ``docs/datasets.md`` for every format: where to get it, what is read, units and axis conversions.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

Format = Literal["scannet", "7scenes", "tum", "iclnuim", "rgbdscenes", "colmap", "nerfstudio"]


@dataclass
class ConvertConfig:
    """Convert ScanNet / 7-Scenes / TUM RGB-D / ICL-NUIM / RGB-D Scenes v2 / COLMAP / nerfstudio input."""

    format: tyro.conf.Positional[Format]
    """Input format."""
    src: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SRC")]]
    """Input: a dataset root, a scene/sequence folder or file (.sens, transforms.json), or a COLMAP project."""
    out: Path
    """Output folder: dataset formats write OUT/<scene name>, capture formats (colmap, nerfstudio) write OUT. It may
    not be the source folder or contain it (nor --images-dir, --depth-dir, --rendered-depth); one conversion at a
    time per OUT (lock file .OUT.lock beside it)."""
    frame_skip: int = 1
    """Keep every K-th source frame (frame names keep the source index)."""
    size: str | None = None
    """Output size WIDTHxHEIGHT (e.g. 640x480); colour INTER_AREA/LINEAR, depth NEAREST, K scaled. Default: keep."""
    split_file: Path | None = None
    """Convert only the scenes listed in this file (one name per line), e.g. ScanNet's scannetv2_val.txt."""
    overwrite: bool = False
    """Convert again scenes that are already complete (otherwise they are skipped)."""
    rendered_depth: Path | None = None
    """7scenes: folder of rendered depth maps (registered to colour) used instead of the raw Kinect depth."""
    max_time_gap: float = 0.02
    """tum: largest timestamp gap in seconds when pairing depth with colour and ground-truth poses."""
    tum_intrinsics: Literal["camera", "official"] = "camera"
    """tum: 'camera' = freiburg1/2/3 calibration from the sequence name; 'official' = 525/525/320/240."""
    intrinsics: tuple[float, float, float, float] | None = None
    """7scenes/tum/iclnuim/rgbdscenes: fx fy cx cy at the source resolution, replacing the dataset's values."""
    depth_dir: Path | None = None
    """colmap/nerfstudio: folder of depth maps named like the images (.png or .npy)."""
    depth_unit: float = 0.001
    """colmap/nerfstudio: metres per depth unit (0.001 = millimetre PNGs)."""
    scale: float = 1.0
    """colmap/nerfstudio: metric scale factor multiplying the pose translations (SfM is scale-free)."""
    undistort: bool = False
    """colmap/nerfstudio: remove lens distortion with OpenCV (default: ignore it with a warning)."""
    images_dir: Path | None = None
    """colmap: folder of the images named in images.txt (default: images/ beside sparse/)."""
    half_pixel: bool = True
    """colmap/nerfstudio: subtract 0.5 px from cx, cy (their pixel centres are at +0.5; ours at integers)."""


def run(config: ConvertConfig) -> int:
    """Convert, then re-check every resulting scene with ``load_scene``; returns the exit status."""
    from videomvs.convert import FORMATS, convert
    from videomvs.convert.common import ConvertOptions, parse_size
    from videomvs.data.scene import load_scene
    from videomvs.errors import ConfigError
    from videomvs.outputs import output_lock, refuse_overlap

    # the output folder: never the source (or around it), one run at a time; checked before anything is read
    source = config.src  # a missing one is reported by the converter
    source_folder = source if source.is_dir() else (source.parent if source.exists() else None)
    refuse_overlap(config.out, inputs=[source_folder, config.images_dir, config.depth_dir, config.rendered_depth])
    if config.out.exists() and not config.out.is_dir():
        raise ConfigError(f"--out {config.out} is an existing file; expected a folder")
    options = ConvertOptions(
        frame_skip=config.frame_skip,
        size=parse_size(config.size) if config.size is not None else None,
        split_file=config.split_file,
        overwrite=config.overwrite,
        rendered_depth=config.rendered_depth,
        max_time_gap=config.max_time_gap,
        tum_intrinsics=config.tum_intrinsics,
        intrinsics=config.intrinsics,
        depth_dir=config.depth_dir,
        depth_unit=config.depth_unit,
        scale=config.scale,
        undistort=config.undistort,
        images_dir=config.images_dir,
        half_pixel=config.half_pixel,
    )
    with output_lock(config.out):
        _remove_stale_partials(config.out, multi=FORMATS[config.format][1])
        results = convert(config.format, config.src, config.out, options)
    for r in results:
        if r.status == "skipped":  # converted scenes were fully validated before their rename
            load_scene(r.path, check_files=False)
    n_conv = sum(r.status == "converted" for r in results)
    print(f"done: {n_conv} scene(s) converted, {len(results) - n_conv} already complete, in {config.out}")
    return 0


def _remove_stale_partials(out: Path, multi: bool) -> None:
    """Remove the temporary scene folders (``.NAME.partial``, and ``.NAME.old`` of an ``--overwrite``) a killed
    conversion into ``out`` left behind; called holding the lock of ``out``, so no live conversion owns them."""
    import shutil

    from videomvs.convert.common import MARKER_NAME, PARTIAL_PREFIX, PARTIAL_SUFFIX

    if multi:
        candidates = list(out.iterdir()) if out.is_dir() else []
    else:
        candidates = [out.parent / f"{PARTIAL_PREFIX}{out.name}{suffix}" for suffix in (PARTIAL_SUFFIX, ".old")]
    for path in candidates:
        name = path.name
        if not (name.startswith(PARTIAL_PREFIX) and path.is_dir() and not path.is_symlink()):
            continue
        if name.endswith(PARTIAL_SUFFIX) or (name.endswith(".old") and (path / MARKER_NAME).is_file()):
            shutil.rmtree(path, ignore_errors=True)
