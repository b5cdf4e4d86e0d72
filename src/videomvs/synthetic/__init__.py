"""The embedded synthetic worlds: procedural posed RGB-D video of furnished rooms.

``SyntheticScene(SyntheticConfig(seed=...))`` builds a random room (objects, textures, lights) in one of the worlds
of :data:`videomvs.synthetic.world_registry.WORLDS`, a hand-held scanning trajectory and phone-like intrinsics, and
renders exact depth and shaded images by ray casting. ``write_scene`` stores a scene in the project's scene layout.
See ``docs/synthetic.md``.

The public names (:data:`__all__`) are imported on first access, so the light modules (e.g.
:mod:`videomvs.synthetic.world_registry`, read by the command-line configurations) load without torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from videomvs._lazy import lazy_exports

_SCENE = "videomvs.synthetic.procedural"
_LAZY: dict[str, str] = {
    "intrinsics_from_fov": "videomvs.synthetic.intrinsics",
    "sample_intrinsics": "videomvs.synthetic.intrinsics",
    "Renderer": "videomvs.synthetic.render",
    "RenderOutput": "videomvs.synthetic.render",
    **{name: _SCENE for name in ("AlbedoField", "Box", "Cylinder", "DirectionalLight", "FreeSpace", "GeneratedScene",
                                 "Material", "PointLight", "Quad", "Room", "SceneGeometry", "Sphere",
                                 "generate_scene")},
    "generate_trajectory": "videomvs.synthetic.trajectory",
    "look_rotation": "videomvs.synthetic.trajectory",
    "SyntheticConfig": "videomvs.synthetic.world",
    "SyntheticFrame": "videomvs.synthetic.world",
    "SyntheticScene": "videomvs.synthetic.world",
    "World": "videomvs.synthetic.world_registry",
    "WORLDS": "videomvs.synthetic.world_registry",
    "write_scene": "videomvs.synthetic.writer",
}
"""Public name → the module that defines it (imported on first attribute access)."""

__all__ = [
    "AlbedoField",
    "Box",
    "Cylinder",
    "DirectionalLight",
    "FreeSpace",
    "GeneratedScene",
    "Material",
    "PointLight",
    "Quad",
    "RenderOutput",
    "Renderer",
    "Room",
    "SceneGeometry",
    "Sphere",
    "SyntheticConfig",
    "SyntheticFrame",
    "SyntheticScene",
    "WORLDS",
    "World",
    "generate_scene",
    "generate_trajectory",
    "intrinsics_from_fov",
    "look_rotation",
    "sample_intrinsics",
    "write_scene",
]

if TYPE_CHECKING:
    from videomvs.synthetic.intrinsics import intrinsics_from_fov, sample_intrinsics
    from videomvs.synthetic.render import Renderer, RenderOutput
    from videomvs.synthetic.procedural import (
        AlbedoField,
        Box,
        Cylinder,
        DirectionalLight,
        FreeSpace,
        GeneratedScene,
        Material,
        PointLight,
        Quad,
        Room,
        SceneGeometry,
        Sphere,
        generate_scene,
    )
    from videomvs.synthetic.trajectory import generate_trajectory, look_rotation
    from videomvs.synthetic.world import SyntheticConfig, SyntheticFrame, SyntheticScene
    from videomvs.synthetic.world_registry import WORLDS, World
    from videomvs.synthetic.writer import write_scene


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, __all__, globals())
