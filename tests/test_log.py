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
