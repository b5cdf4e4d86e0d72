"""One size parser for every ``--size``-like option, one colour-image reader for scenes and converters."""

from __future__ import annotations

import functools

import pytest

from videomvs.config_utils import parse_size
from videomvs.errors import ConfigError


def test_parse_size_accepts_the_usual_spellings():
    assert parse_size("640x480") == (640, 480)
    assert parse_size(" 32X24 ") == (32, 24)
    assert parse_size("320×256") == (320, 256)
    assert parse_size("320 x 256", multiple=32) == (320, 256)


@pytest.mark.parametrize("bad", ["640", "640x", "x480", "640*480", "-1x5", "+32x32", "1.5x2", "", "axb", "32x32x3"])
def test_parse_size_names_the_option_and_the_form(bad):
    with pytest.raises(ConfigError, match=r"^--data\.image-size must look like WIDTHxHEIGHT \(e\.g\. 320x256\)"):
        parse_size(bad, "--data.image-size")


def test_parse_size_positive_and_multiples():
    for bad in ("0x10", "10x0"):
        with pytest.raises(ConfigError, match="--size .*positive"):
            parse_size(bad)
    with pytest.raises(ConfigError, match=r"--size 300x256: width and height must be positive multiples of 32"):
        parse_size("300x256", multiple=32)
    assert parse_size("300x250") == (300, 250)  # any size without a multiple


def test_every_command_uses_the_one_parser():
    from videomvs.commands import predict, synth
    from videomvs.convert import common
    from videomvs.train import config

    assert synth.parse_size is parse_size and common.parse_size is parse_size and config.parse_size is parse_size
    network_size = predict.parse_size  # network input sizes: multiples of 32
    assert network_size is parse_size or (
        isinstance(network_size, functools.partial) and network_size.func is parse_size
        and network_size.keywords.get("multiple") == 32
    )
    with pytest.raises(ConfigError, match="multiples of 32"):
        predict.parse_size("300x256")


def test_train_size_options():
    from videomvs.train.config import DataConfig

    with pytest.raises(ConfigError, match=r"--data\.image-size 100x96: width and height must be positive multiples"):
        DataConfig(synthetic_train=1, image_size="100x96").validate()
    with pytest.raises(ConfigError, match=r"--data\.synthetic-size must look like"):
        DataConfig(synthetic_train=1, synthetic_size="big").validate()
    DataConfig(synthetic_train=1, image_size="96x96", synthetic_size="100x75").validate()


def test_converters_read_colour_with_the_scene_reader():
    from videomvs.convert import common
    from videomvs.data.scene import read_image_rgb

    assert common.read_color is read_image_rgb
