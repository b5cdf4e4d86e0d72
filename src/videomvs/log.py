"""The project's logger: library code reports through :data:`logger` (``logging.getLogger("videomvs")``), never
``print``.

By default the logger writes INFO and above to the current ``sys.stderr`` (looked up at each record, so pytest's
capture and redirections see it), message only, as the command line shows it. An application that configures
logging itself can replace that: ``logging.getLogger("videomvs").handlers.clear()`` and set its own handlers,
level or propagation.
"""

from __future__ import annotations

import logging
import sys


class _StderrHandler(logging.StreamHandler):
    """A stream handler bound to whatever ``sys.stderr`` is when a record is emitted."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self):  # noqa: D401 - property
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:  # StreamHandler.__init__ assigns it
        pass


#: The ``videomvs`` logger.
logger = logging.getLogger("videomvs")
if not logger.handlers:
    _handler = _StderrHandler()
    _handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
