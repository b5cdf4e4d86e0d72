"""The official DeepVideoMVS keyframe index files: their file names, line format, parser and writer.

::

    ROOT/indices/keyframe+DATASET+SCENE+nmeas+N
      REF M1 M2 …      one line per keyframe: the reference image name, then its measurement frame names
      TRACKING LOST    a loss of tracking (the keyframe buffer was cleared)

Names are separated by single spaces, every line ends with ``\\n``, and there is no header (``docs/scenes.md``).
Written by ``videomvs keyframes`` (:func:`videomvs.keyframes.keyframe_lines`) and the suite's every-K selection
(:func:`videomvs.suite.every_k_lines`); read by ``videomvs predict --keyframes`` and ``evaluate-suite``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence

from videomvs.errors import SceneError
from videomvs.io_utils import write_text_atomic

INDICES_DIR = "indices"
"""Folder of official keyframe index files, directly under ROOT (and optionally inside a scene folder)."""

TRACKING_LOST_LINE = "TRACKING LOST"
"""The line the official simulation writes to an index file when tracking is lost."""


def index_file_name(dataset: str, scene: str, n_measurement: int) -> str:
    """The official index file name ``keyframe+DATASET+SCENE+nmeas+N``.

    Args:
        dataset: the dataset (folder) name; scene: the scene (folder) name.
        n_measurement: measurement frames per keyframe.

    Returns:
        The file name (no folder).
    """
    return f"keyframe+{dataset}+{scene}+nmeas+{n_measurement}"


def index_line(reference: str, measurements: Iterable[str]) -> str:
    """One keyframe's line, ``"REF M1 M2 …"`` (no newline).

    Args:
        reference: the keyframe's image name.
        measurements: its measurement frame names, in the order to write them.

    Returns:
        The names separated by single spaces.
    """
    return " ".join([reference, *measurements])


def index_text(lines: Iterable[str]) -> str:
    """The text of an index file: every line followed by ``\\n``, no header.

    Args:
        lines: the lines, without newlines (:func:`index_line` or :data:`TRACKING_LOST_LINE`).

    Returns:
        The file's text.
    """
    return "".join(line + "\n" for line in lines)


def write_index_file(path: str | os.PathLike, lines: Iterable[str]) -> None:
    """Write an index file atomically.

    Args:
        path: the file to write.
        lines: the lines, without newlines.
    """
    write_text_atomic(path, index_text(lines))


def parse_index_lines(lines: Iterable[str], names: Sequence[str], source: str = "index file") -> list[list[str] | None]:
    """Parse an official keyframe index file: ``REF M1 M2 …`` per line, ``TRACKING LOST`` → None.

    Args:
        lines: the file's lines (surrounding whitespace and blank lines are ignored).
        names: the scene's image names; every name in a line must be one of them.
        source: what to call the file in error messages.

    Returns:
        Per non-blank line, its names (reference first) or None for a loss of tracking.

    Raises:
        SceneError: a name that is not in ``names`` (with the line number), or a line with fewer than two names.
    """
    known = set(names)
    out: list[list[str] | None] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line:
            continue
        if line == TRACKING_LOST_LINE:
            out.append(None)
            continue
        parts = line.split()
        if len(parts) < 2:
            raise SceneError(f"{source}, line {number}: expected a reference name and ≥ 1 measurement name: {line!r}")
        unknown = [p for p in parts if p not in known]
        if unknown:
            raise SceneError(f"{source}, line {number}: {unknown} are not images of the scene")
        out.append(parts)
    return out
