"""Library code reports through the ``videomvs`` logger (no ``print`` outside the command layer)."""

from __future__ import annotations

import ast
import logging
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "videomvs"


def test_logger_writes_to_the_current_stderr(capsys):
    from videomvs.log import logger

    logger.info("hello from the library")
    logger.debug("not shown")
    err = capsys.readouterr().err
    assert "hello from the library" in err and "not shown" not in err
    assert logging.getLogger("videomvs") is logger


def test_no_print_in_library_code():
    """``print`` belongs to the command layer (cli.py, commands/); library modules use the logger."""
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC)
        if rel.parts[0] == "commands" or rel.name == "cli.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                offenders.append(f"{rel}:{node.lineno}")
    assert not offenders, f"print() in library code: {offenders}"


def test_progress_is_plain_lines_off_a_terminal(capsys, monkeypatch):
    """Written to a file or a pipe (not a terminal), progress is whole lines without carriage returns, at most one
    per PLAIN_INTERVAL_S seconds however fast the loop runs; postfix updates do not force lines."""
    import videomvs.log as log

    bar = log.progress(range(50_000), desc="adapt", unit="step")
    for i in bar:
        if i % 10 == 0:
            bar.set_postfix(loss=f"{i:.4f}")
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err and 2 <= len(lines) <= 4, lines  # the first and the last line (and maybe one timed)
    assert lines[-1].startswith("adapt: 100%") and "50000/50000" in lines[-1]
    closing = log.progress(total=3, desc="blank", leave=False)
    closing.update(3)
    closing.close()
    assert "\r" not in capsys.readouterr().err
    assert list(log.progress(range(5), disable=True)) == list(range(5)) and capsys.readouterr().err == ""


def test_progress_on_a_terminal_is_tqdm(monkeypatch):
    import io
    import sys

    import videomvs.log as log

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    monkeypatch.setattr(sys, "stderr", tty)
    for _ in log.progress(range(3), desc="frames"):
        pass
    assert "\r" in tty.getvalue()  # tqdm's own repaint on a terminal
