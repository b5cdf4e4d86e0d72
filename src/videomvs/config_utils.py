"""Parsing helpers shared by the command-line configs."""

from __future__ import annotations

import functools
import re

from videomvs.errors import ConfigError

_SIZE_RE = re.compile(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*")


def parse_size(text: str, option: str = "--size", multiple: int = 1) -> tuple[int, int]:
    """Parse an image size ``"WIDTHxHEIGHT"`` (e.g. ``"320x256"``; ``X`` or ``×`` also separate, spaces are
    ignored) into ``(width, height)``.

    Args:
        text: the option's value.
        option: the option's name, for the message (e.g. ``"--data.image-size"``).
        multiple: width and height must be multiples of this (32 for network input sizes; 1: any size).

    Returns:
        ``(width, height)``, both positive.

    Raises:
        ConfigError: naming ``option``, if ``text`` is not two integers separated by ``x``, or a value is zero or
            not a multiple of ``multiple``.
    """
    match = _SIZE_RE.fullmatch(str(text))
    if not match:
        raise ConfigError(f"{option} must look like WIDTHxHEIGHT (e.g. 320x256), got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if width < 1 or height < 1:
        raise ConfigError(f"{option} {text}: width and height must be positive")
    if multiple > 1 and (width % multiple or height % multiple):
        raise ConfigError(f"{option} {text}: width and height must be positive multiples of {multiple}")
    return width, height


NETWORK_SIZE_MULTIPLE = 32
"""Network input widths and heights must be multiples of 32."""

parse_network_size = functools.partial(parse_size, multiple=NETWORK_SIZE_MULTIPLE)
"""``parse_network_size(text, option="--size")``: :func:`parse_size` for network input sizes (multiples of 32)."""
