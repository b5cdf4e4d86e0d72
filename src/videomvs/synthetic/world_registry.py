"""The registry of synthetic worlds: one :class:`World` per name, in :data:`WORLDS`.

A world is what differs between the synthetic worlds: the room generator, the renderer, where the camera looks,
the world options only it has and what it needs installed. The rest (intrinsics, trajectories, exposure, blur,
noise, the sensor options, the writer) is shared and lives in :class:`~videomvs.synthetic.world.SyntheticScene`.

Names, since three modules are about a "scene": :mod:`videomvs.synthetic.world` holds the configuration
(:class:`~videomvs.synthetic.world.SyntheticConfig`) and the rendered video
(:class:`~videomvs.synthetic.world.SyntheticScene`); :mod:`videomvs.synthetic.procedural` is the *procedural* world's
generator and its primitives; :mod:`videomvs.synthetic.rooms` the *rooms* world's generator;
:mod:`videomvs.data.scene` reads scene folders on disk (any source, real or synthetic).

Adding a world: a class with the attributes and methods of :class:`World` and one entry in :data:`WORLDS`; the
command-line choices (``videomvs synth --world``, ``train --data.world``, ``demo --world``), the validation of
:class:`~videomvs.synthetic.world.SyntheticConfig` and the error messages follow. This module imports nothing heavy
(the generators and renderers are imported when a world is used), so the command line stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, Protocol

from videomvs.errors import ConfigError

if TYPE_CHECKING:
    import numpy as np
    import torch

    from videomvs.synthetic.meshworld import MeshWorld
    from videomvs.synthetic.procedural import GeneratedScene
    from videomvs.synthetic.world import SyntheticConfig

#: Distances (m) of the points the camera looks at in the rooms world: close-ups of furniture and corners too.
ROOMS_LOOK_DISTANCE = (0.5, 5.0)


class World(Protocol):
    """What a synthetic world provides to :class:`~videomvs.synthetic.world.SyntheticScene`.

    Attributes:
        name: the name in :data:`WORLDS` and on the command line.
        description: one line for help texts and error messages.
        needs_assets: whether it reads installed data (the rooms world: the Debian packages that ``make venv``
            installs, docs/synthetic.md); :meth:`check_available` then says what is missing.
        options: the world options (fields of :class:`~videomvs.synthetic.world.SyntheticConfig`) that only
            this world has, besides the shared ones (hand-held motion, wide field of view, sensor, rolling shutter).
        auto_exposure: settle one exposure gain for the scene from a few renders (as a camera would).
    """

    name: str
    description: str
    needs_assets: bool
    options: tuple[str, ...]
    auto_exposure: bool

    def check_available(self) -> None:
        """Raise :class:`~videomvs.errors.ConfigError` (naming what to install) if the world cannot be generated."""

    def generate(self, rng: np.random.Generator, config: SyntheticConfig) -> GeneratedScene | MeshWorld:
        """The room of ``config``, drawn from ``rng`` (the scene's main stream: it is used afterwards for the
        intrinsics and the trajectory, so the number of draws is part of the world's output)."""

    def look_distance(self) -> tuple[float, float]:
        """Range (m) of the distances of the points the camera looks at."""

    def renderer(self, generated: Any, K_33: np.ndarray, config: SyntheticConfig, *, device: str | torch.device,
                 cpu_threads: int | None) -> Any:
        """The renderer of ``generated``: an object with ``render(world_T_cam) -> RenderOutput``."""


class ProceduralWorld:
    """Boxes, spheres, cylinders and panels with procedural textures (:mod:`videomvs.synthetic.procedural`), ray-cast
    by torch (:class:`~videomvs.synthetic.render.Renderer`, CPU or CUDA); always available."""

    name = "procedural"
    description = "analytic shapes with procedural textures (always available)"
    needs_assets = False
    options: tuple[str, ...] = ()
    auto_exposure = False

    def check_available(self) -> None:
        pass

    def generate(self, rng, config):
        from videomvs.synthetic.procedural import generate_scene

        return generate_scene(rng, n_objects=config.n_objects, texture_size=config.texture_size)

    def look_distance(self) -> tuple[float, float]:
        from videomvs.synthetic.trajectory import LOOK_DISTANCE

        return LOOK_DISTANCE

    def renderer(self, generated, K_33, config, *, device, cpu_threads):
        from videomvs.synthetic.render import Renderer

        return Renderer(generated.geometry, K_33, config.width, config.height, device=device,
                        cpu_threads=cpu_threads)


class RoomsWorld:
    """Furnished rooms from the Sweet Home 3D furniture models and photo textures of Debian packages
    (:mod:`videomvs.synthetic.rooms`), triangle meshes ray-cast on the CPU
    (:class:`~videomvs.synthetic.raycast.MeshRenderer`)."""

    name = "rooms"
    description = "furnished rooms: furniture models and photo textures (needs the Debian packages, docs/synthetic.md)"
    needs_assets = True
    options: tuple[str, ...] = ("clutter", "photo_surfaces", "glossy", "lighting")
    auto_exposure = True

    def check_available(self) -> None:
        from videomvs.synthetic.assets import load_index

        load_index()  # raises AssetsMissing (a ConfigError) naming the packages

    def generate(self, rng, config):
        from videomvs.synthetic.roomopts import room_options
        from videomvs.synthetic.rooms import generate_rooms

        return generate_rooms(rng, n_objects=config.n_objects, max_texture_side=config.texture_size,
                              options=room_options(config))

    def look_distance(self) -> tuple[float, float]:
        return ROOMS_LOOK_DISTANCE

    def renderer(self, generated, K_33, config, *, device, cpu_threads):
        from videomvs.synthetic.raycast import MeshRenderer

        # ray casting runs on the CPU with every core (Embree and Numba's pool, unlike torch's OpenMP, stay fast on
        # a busy machine); frames move to ``device`` afterwards; with the lighting option the sun through the
        # windows casts shadows too
        extra = {"shadow_lights": 2} if config.lighting else {}
        return MeshRenderer(generated, K_33, config.width, config.height, cpu_threads=None, **extra)


#: The synthetic worlds by name (the first is the default).
WORLDS: dict[str, World] = {world.name: world for world in (ProceduralWorld(), RoomsWorld())}

#: The world names as a ``Literal`` type, for the command-line configurations (tyro reads the choices from it).
WorldName = Literal[tuple(WORLDS)]  # type: ignore[valid-type]


def get_world(name: str) -> World:
    """The world called ``name``.

    Raises:
        ConfigError: no such world (the message lists the known ones).
    """
    world = WORLDS.get(name)
    if world is None:
        raise ConfigError(f"world must be one of {', '.join(WORLDS)}, got {name!r}")
    return world


def world_specific_options() -> tuple[str, ...]:
    """The world options that only some worlds have (the union of :attr:`World.options`, in registry order)."""
    return tuple(dict.fromkeys(name for world in WORLDS.values() for name in world.options))


def worlds_with(options) -> list[str]:
    """The names of the worlds that have every one of ``options``."""
    return [name for name, world in WORLDS.items() if set(options) <= set(world.options)]
