"""Dataset and capture converters into the project's scene layout (``videomvs convert``).

One module per format; each exposes ``discover(src, options) -> list[Candidate]`` and ``OPTION_NAMES`` (the
:class:`~videomvs.convert.common.ConvertOptions` fields it reads). :func:`convert` runs one of them.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Callable

from videomvs.convert.common import ConvertOptions, SceneResult, convert_candidates, select_candidates
from videomvs.errors import ConfigError
from videomvs.log import logger

# format name -> (module, whether SRC holds several scenes written to OUT/<scene name>)
FORMATS: dict[str, tuple[str, bool]] = {
    "scannet": ("videomvs.convert.scannet", True),
    "7scenes": ("videomvs.convert.sevenscenes", True),
    "tum": ("videomvs.convert.tum", True),
    "iclnuim": ("videomvs.convert.iclnuim", True),
    "rgbdscenes": ("videomvs.convert.rgbdscenes", True),
    "colmap": ("videomvs.convert.colmap", False),
    "nerfstudio": ("videomvs.convert.nerfstudio", False),
    "3dscannerapp": ("videomvs.convert.scanner3d", False),
    "strayscanner": ("videomvs.convert.strayscanner", False),
    "record3d": ("videomvs.convert.record3d", False),
    "arkitscenes": ("videomvs.convert.arkitscenes", True),
    "video": ("videomvs.convert.video", False),
}


GENERIC_OPTIONS = ("frame_skip", "size", "split_file", "overwrite")


def check_options(fmt: str, options: ConvertOptions, option_names: tuple[str, ...]) -> None:
    """Refuse options set away from their defaults that format ``fmt`` does not read (a likely mistake)."""
    defaults = ConvertOptions()
    unused = [f.name for f in dataclasses.fields(ConvertOptions)
              if f.name not in GENERIC_OPTIONS and f.name not in option_names
              and getattr(options, f.name) != getattr(defaults, f.name)]
    if unused:
        flags = ", ".join("--" + n.replace("_", "-") for n in unused)
        raise ConfigError(f"{flags} do(es) not apply to format {fmt!r}")


def convert(fmt: str, src: str | Path, out: str | Path, options: ConvertOptions | None = None,
            log: Callable[[str], None] = logger.info) -> list[SceneResult]:
    """Convert the scene(s) of format ``fmt`` found at ``src``.

    Dataset formats (scannet, 7scenes, tum, iclnuim, rgbdscenes, arkitscenes) write each scene to
    ``out/<scene name>``; capture formats (colmap, nerfstudio, 3dscannerapp, strayscanner, record3d, video) write
    their one scene to ``out`` itself.

    Args:
        fmt: one of :data:`FORMATS`.
        src: input file or folder.
        out: output folder.
        options: conversion options (defaults when None).
        log: where progress lines go (default: the ``videomvs`` logger, INFO; the commands pass ``print``).

    Returns:
        One :class:`SceneResult` per converted or skipped scene.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown format {fmt!r}; choose one of {', '.join(FORMATS)}")
    options = options or ConvertOptions()
    module_name, multi = FORMATS[fmt]
    module = importlib.import_module(module_name)
    check_options(fmt, options, module.OPTION_NAMES)
    src, out = Path(src), Path(out)
    candidates = select_candidates(module.discover(src, options), options.split_file, src)
    out_for = (lambda c: out / c.name) if multi else (lambda c: out)
    return convert_candidates(fmt, candidates, out_for, options, module.OPTION_NAMES, log=log)


__all__ = ["FORMATS", "ConvertOptions", "SceneResult", "convert"]
