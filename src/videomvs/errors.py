"""User-facing errors.

Every error that a user can cause (bad input files, bad arguments, missing optional packages) is raised as a
subclass of :class:`VideomvsError`. The CLI prints its message, without a traceback, and exits with status 2.
"""

from __future__ import annotations


class VideomvsError(Exception):
    """Base class of errors caused by the user's input; the message says what, where and what was expected."""


class SceneError(VideomvsError):
    """A scene folder is malformed (missing files, unreadable images, bad poses or intrinsics, ...)."""


class WeightsError(VideomvsError):
    """A weights file is missing, unreadable, or does not match the architecture."""


class ConfigError(VideomvsError):
    """Inconsistent command-line or configuration values."""


class MissingDependencyError(VideomvsError):
    """An optional package is needed for this command; the message says how to install it."""
