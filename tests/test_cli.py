"""The ``videomvs`` dispatcher: --version, mistyped commands, help texts, SIGTERM handled like Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from videomvs import cli
from videomvs.cli import COMMANDS, main

VIDEOMVS = Path(sys.executable).with_name("videomvs")


def test_version(capsys):
    for flag in ("--version", "-V"):
        assert main([flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith("videomvs ") and out.split()[1][0].isdigit(), out
    from importlib.metadata import version

    assert main(["--version"]) == 0 and capsys.readouterr().out == f"videomvs {version('videomvs')}\n"


def test_console_script_version():
    proc = subprocess.run([str(VIDEOMVS), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.startswith("videomvs 0.") and proc.stderr == ""


@pytest.mark.parametrize("typed, meant", [("predcit", "predict"), ("keyframe", "keyframes"), ("evalute", "evaluate"),
                                          ("mesh_metrics", "mesh-metrics"), ("sytnh", "synth")])
def test_mistyped_command_suggests_the_nearest(capsys, typed, meant):
    assert main([typed]) == 2
    err = capsys.readouterr().err
    assert f"unknown command {typed!r}; did you mean {meant!r}?" in err
    assert "commands:" in err  # followed by the usage


def test_unrelated_command_and_options_before_the_command(capsys):
    assert main(["frobnicate"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'frobnicate'" in err and "did you mean" not in err
    assert main(["--verbose"]) == 2
    assert "unknown option '--verbose'" in capsys.readouterr().err


def _help(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as info:
        main([*args, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help_is_plain_text_without_none_metavars(capsys, name):
    text = _help(capsys, name)
    assert text.startswith(f"usage: videomvs {name}")
    for raw in ("``", ":class:", ":func:", ":meth:", "{None}", "{None,"):
        assert raw not in text, f"videomvs {name} --help shows {raw!r}"


def test_help_shows_the_full_description(capsys):
    text = _help(capsys, "predict")
    # the config docstring's second paragraph: the list of outputs
    for output in ("DIR/predictions.npz", "DIR/keyframes.txt", "DIR/metrics.json"):
        assert output in text
    flat = " ".join(text.replace("│", " ").split())  # the option table, unwrapped
    assert "(`input_size`, e.g." in flat  # ``input_size`` in the field docstring
    assert "--weights PATH" in text and "--network {fusion,pair}" in text and "--max-frames INT" in text
    assert "Each line is a reference (keyframe) image name" in _help(capsys, "keyframes")
    assert "pair" in _help(capsys, "train")  # a union of configs: its one-line help and subcommands


def test_optional_values_still_accept_none():
    from videomvs.commands.predict import PredictConfig

    cfg = cli.parse_config("predict", PredictConfig, ["scene", "--out", "o", "--weights", "None", "--network", "None"])
    assert cfg.weights is None and cfg.network is None
    cfg = cli.parse_config("predict", PredictConfig, ["scene", "--out", "o", "--weights", "w.safetensors",
                                                     "--network", "pair", "--max-frames", "3"])
    assert cfg.weights == Path("w.safetensors") and cfg.network == "pair" and cfg.max_frames == 3


def test_plain_text():
    doc = """First line with ``code`` and :class:`~videomvs.data.scene.Scene` and :func:`videomvs.cli.main`.

        A paragraph
        over two lines.

        - an item
          continued
        - another
        """
    assert cli.plain_text(doc) == (
        "First line with `code` and `Scene` and `videomvs.cli.main`.\n\n"
        "A paragraph over two lines.\n\n"
        "- an item continued\n- another"
    )


def test_sigterm_handler_is_restored():
    before = signal.getsignal(signal.SIGTERM)
    with cli.sigterm_as_interrupt():
        assert signal.getsignal(signal.SIGTERM) is cli._raise_terminated
        with pytest.raises(cli.Terminated):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises in the main thread as soon as the signal arrives
    assert signal.getsignal(signal.SIGTERM) is before


def test_sigterm_cleans_up_like_ctrl_c(tmp_path):
    """``videomvs synth`` of many frames gets SIGTERM while writing: it exits 143 and leaves no temporary folder."""
    out = tmp_path / "scene"
    proc = subprocess.Popen(
        [str(VIDEOMVS), "synth", "--out", str(out), "--frames", "5000", "--size", "64x48", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not any(tmp_path.glob("scene.tmp-*/images/*.png")):  # frames are being written
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "synth wrote no frame within 120 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, stderr
    assert "videomvs synth: terminated" in stderr and "Traceback" not in stderr
    assert list(tmp_path.iterdir()) == []  # neither scene/ nor scene.tmp-*
