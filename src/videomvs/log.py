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


PLAIN_INTERVAL_S = 5.0
"""Seconds between progress lines when stderr is not a terminal (a file, a pipe, CI, ``nohup``)."""


class _PlainLines:
    """A text stream for tqdm that turns its carriage-return repaints into whole lines on ``sys.stderr`` (looked up
    at each write, as the logger's handler): the bar's text, once per refresh, and nothing for the blank-outs of
    bars that do not leave a last line."""

    def write(self, text: str) -> int:
        line = text.replace("\r", "").replace("\x1b[A", "").strip()
        if line:
            sys.stderr.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        sys.stderr.flush()


def progress(iterable=None, *, desc: str | None = None, total: int | None = None, unit: str = "it",
             disable: bool = False, leave: bool = True, initial: int = 0, **kwargs):
    """The project's progress bar: tqdm on a terminal; elsewhere plain lines, at most one per
    :data:`PLAIN_INTERVAL_S` seconds (a 5-minute run writes about 60 lines, not 250 KB of repaints).

    Args:
        iterable: what to iterate over (or None, with ``total`` and ``update``).
        desc, total, unit, leave, initial: as tqdm's.
        disable: no output at all.
        **kwargs: further tqdm options (e.g. ``dynamic_ncols``), used on a terminal only.
    Returns:
        A ``tqdm`` object (iterate it, or call ``update`` / ``set_postfix`` / ``close``).
    """
    from tqdm import tqdm

    interactive = hasattr(sys.stderr, "isatty") and sys.stderr.isatty()
    if interactive or disable:
        return tqdm(iterable, desc=desc, total=total, unit=unit, disable=disable, leave=leave, initial=initial,
                    **kwargs)

    class PlainTqdm(tqdm):
        """tqdm whose postfix updates wait for the next timed line instead of forcing one."""

        def set_postfix(self, ordered_dict=None, refresh=True, **kw):
            super().set_postfix(ordered_dict, refresh=False, **kw)

        def set_postfix_str(self, s="", refresh=True):
            super().set_postfix_str(s, refresh=False)

    return PlainTqdm(iterable, desc=desc, total=total, unit=unit, leave=True, initial=initial, file=_PlainLines(),
                     mininterval=PLAIN_INTERVAL_S, maxinterval=PLAIN_INTERVAL_S * 4, miniters=1, ncols=100,
                     dynamic_ncols=False, ascii=True)
