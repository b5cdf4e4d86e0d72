"""The registry of synthetic worlds (videomvs.synthetic.world_registry): every registered world is a choice of the
command line and passes validation, an unknown world names the known ones, and a world registered in a test
generates and renders a scene through SyntheticScene (tiny size, fast)."""

from __future__ import annotations

import subprocess
import sys
import typing

import numpy as np
import pytest

from videomvs.commands.demo import DemoConfig
from videomvs.commands.synth import SynthConfig
from videomvs.errors import ConfigError
from videomvs.synthetic import SyntheticConfig, SyntheticScene
from videomvs.synthetic import world_registry
from videomvs.synthetic.world import ROOMS_OPTIONS, WORLD_OPTIONS
from videomvs.synthetic.world_registry import WORLDS, ProceduralWorld, get_world
from videomvs.train.config import DataConfig


def _choices(config_class, field: str) -> tuple[str, ...]:
    return typing.get_args(typing.get_type_hints(config_class)[field])


def test_every_world_is_a_command_line_choice():
    assert list(WORLDS) == ["procedural", "rooms"]
    assert _choices(SynthConfig, "world") == tuple(WORLDS)
    assert _choices(DemoConfig, "world") == ("auto", *WORLDS)
    assert _choices(DataConfig, "world") == (*WORLDS, "mix")
    assert SyntheticConfig().world == next(iter(WORLDS))  # the first world is the default


def test_synth_help_lists_the_worlds_without_importing_torch():
    code = ("import sys; from videomvs.commands import synth; from videomvs.synthetic import world_registry; "
            "assert 'torch' not in sys.modules and 'numpy' not in sys.modules, 'heavy import'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("name", list(WORLDS))
def test_every_world_validates(name):
    world = WORLDS[name]
    assert world.name == name and world.description and isinstance(world.needs_assets, bool)
    config = SyntheticConfig(world=name, n_frames=2, width=16, height=16).with_options(WORLD_OPTIONS)
    config.validate()
    assert all(getattr(config, option) == (option in world.options or option not in ROOMS_OPTIONS)
               for option in WORLD_OPTIONS)
    assert get_world(name) is world


def test_unknown_world_names_the_known_ones():
    with pytest.raises(ConfigError, match=r"world must be one of procedural, rooms, got 'nowhere'"):
        SyntheticConfig(world="nowhere").validate()
    with pytest.raises(ConfigError, match="procedural, rooms"):
        get_world("nowhere")
    with pytest.raises(ConfigError, match=r"clutter, lighting need world='rooms', got 'procedural'"):
        SyntheticConfig(world="procedural", clutter=True, lighting=True).validate()


class _EmptyRoomWorld(ProceduralWorld):
    """A toy world: the procedural generator with no objects, its own look distances and one option of its own."""

    name = "empty_room"
    description = "a procedural room without objects (test)"
    options = ("glossy",)

    def generate(self, rng, config):
        from videomvs.synthetic.procedural import generate_scene

        return generate_scene(rng, n_objects=0, texture_size=config.texture_size)

    def look_distance(self):
        return (1.0, 2.0)


def test_a_registered_world_generates_a_scene(monkeypatch):
    monkeypatch.setitem(world_registry.WORLDS, "empty_room", _EmptyRoomWorld())
    config = SyntheticConfig(seed=3, world="empty_room", n_frames=3, width=24, height=16, texture_size=16)
    scene = SyntheticScene(config.with_options(("glossy", "clutter", "handheld")))
    assert scene.config.glossy and not scene.config.clutter and scene.config.handheld  # its options, not rooms'
    assert isinstance(scene.world, _EmptyRoomWorld) and len(scene.generated.geometry.objects) == 0
    image, depth = scene.render(2)
    assert image.shape == (16, 24, 3) and image.dtype == np.uint8 and depth.shape == (16, 24)
    assert np.isfinite(depth).all() and (depth > 0).all()
    with pytest.raises(ConfigError, match="glossy need world='rooms' or world='empty_room'"):
        SyntheticConfig(world="procedural", glossy=True).validate()
    with pytest.raises(ConfigError, match="one of procedural, rooms, empty_room"):
        SyntheticConfig(world="nowhere").validate()
