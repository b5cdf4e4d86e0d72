"""The world options of the rooms world, applied to a finished room (:func:`~videomvs.synthetic.rooms.generate_rooms`
calls :meth:`RoomOptions.apply` last).

Each option draws from its own random stream (:meth:`~videomvs.synthetic.world.SyntheticConfig.option_rng`), so
switching one on leaves the room, the other options and the seed's main stream as they were.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RoomOptions:
    """Which rooms-world options are on, with their random streams (None = off)."""

    clutter: np.random.Generator | None = None
    photo_surfaces: np.random.Generator | None = None
    glossy: np.random.Generator | None = None
    lighting: np.random.Generator | None = None

    def apply(self, b, plan, height: float, ambient: tuple[float, float, float]) -> tuple[float, float, float]:
        """Apply the options in a fixed order (clutter, photographic surfaces, gloss, lighting).

        Args:
            b: the rooms generator's builder.
            plan: its floor plan.
            height: ceiling height (m).
            ambient: the room's ambient light.
        Returns:
            The ambient light (changed by the lighting option).
        """
        if self.clutter is not None:
            from videomvs.synthetic.clutter import add_clutter

            add_clutter(b, plan, height, self.clutter)
        if self.photo_surfaces is not None:
            from videomvs.synthetic.surfaces import photo_surfaces

            photo_surfaces(b, height, self.photo_surfaces)
        if self.glossy is not None:
            from videomvs.synthetic.surfaces import glossy_materials

            glossy_materials(b, height, self.glossy)
        if self.lighting is not None:
            from videomvs.synthetic.lighting import vary_lighting

            ambient = vary_lighting(b, plan, height, self.lighting, ambient)
        return ambient


def room_options(config) -> RoomOptions | None:
    """The :class:`RoomOptions` of a :class:`~videomvs.synthetic.world.SyntheticConfig`, or None when all are off."""
    from videomvs.synthetic.world import ROOMS_OPTIONS

    on = {name: config.option_rng(name) for name in ROOMS_OPTIONS if getattr(config, name)}
    return RoomOptions(**on) if on else None
