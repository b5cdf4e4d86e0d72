"""``videomvs convert FORMAT SRC --out DIR``: convert a dataset or a capture into the scene layout.

See ``docs/datasets.md`` for every format: where to get it, what is read, units and axis conversions.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.convert.common import ConvertOptions

Format = Literal["scannet", "7scenes", "tum", "iclnuim", "rgbdscenes", "colmap", "nerfstudio", "3dscannerapp",
                 "strayscanner", "record3d", "arkitscenes", "video"]


@dataclass
class ConvertConfig:
    """Convert ScanNet / 7-Scenes / TUM RGB-D / ICL-NUIM / RGB-D Scenes v2 / COLMAP / nerfstudio input, a phone
    capture (3D Scanner App, Stray Scanner, Record3D .r3d), an ARKitScenes sequence, or a video file with poses
    (docs/datasets.md, docs/captures.md)."""

    format: tyro.conf.Positional[Format]
    """Input format."""
    src: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SRC")]]
    """Input: a dataset root, a scene/sequence folder or file (.sens, transforms.json, .r3d, .mp4), or a COLMAP
    project."""
    out: Path
    """Output folder: dataset formats (and arkitscenes) write OUT/<scene name>, capture formats (colmap, nerfstudio,
    3dscannerapp, strayscanner, record3d, video) write OUT. It may
    not be the source folder or contain it (nor --images-dir, --depth-dir, --rendered-depth); one conversion at a
    time per OUT (lock file .OUT.lock beside it)."""
    conversion: tyro.conf.OmitArgPrefixes[ConvertOptions] = field(default_factory=ConvertOptions)
    """The conversion options (one definition with the library's :class:`ConvertOptions`)."""
    check: bool = False
    """After converting, print the capture checks of each scene (field of view, image size, depth range, keyframes,
    baseline, pose convention against what the bundled weights were trained on; videomvs.capture_checks)."""


def run(config: ConvertConfig) -> int:
    """Convert, then re-check every resulting scene with ``load_scene``; returns the exit status."""
    from videomvs.convert import FORMATS, convert
    from videomvs.data.scene import load_scene
    from videomvs.errors import ConfigError
    from videomvs.outputs import output_lock, refuse_overlap

    # the output folder: never the source (or around it), one run at a time; checked before anything is read
    source, options = config.src, config.conversion  # a missing source is reported by the converter
    source_folder = source if source.is_dir() else (source.parent if source.exists() else None)
    refuse_overlap(config.out, inputs=[source_folder, options.images_dir, options.depth_dir, options.rendered_depth,
                                   options.poses, options.intrinsics_file])
    if config.out.exists() and not config.out.is_dir():
        raise ConfigError(f"--out {config.out} is an existing file; expected a folder")
    with output_lock(config.out):
        _remove_stale_partials(config.out, multi=FORMATS[config.format][1])
        results = convert(config.format, config.src, config.out, options, log=print)
    for r in results:
        if r.status == "skipped":  # converted scenes were fully validated before their rename
            load_scene(r.path, check_files=False)
    if config.check:
        from videomvs.capture_checks import check_scene, format_checks

        for r in results:
            print(f"{r.path}: " + format_checks(check_scene(load_scene(r.path, check_files=False))))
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
