"""The embedded synthetic world: procedural posed RGB-D video of furnished rooms.

``SyntheticScene(SyntheticConfig(seed=...))`` builds a random room (objects, procedural textures, lights), a
hand-held scanning trajectory and phone-like intrinsics, and renders exact depth and shaded images by vectorized
ray casting (torch, CPU or CUDA). ``write_scene`` stores a scene in the project's scene layout. See
``docs/synthetic.md``.
"""

from videomvs.synthetic.intrinsics import intrinsics_from_fov, sample_intrinsics
from videomvs.synthetic.render import Renderer, RenderOutput
from videomvs.synthetic.scene import (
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
from videomvs.synthetic.writer import write_scene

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
    "generate_scene",
    "generate_trajectory",
    "intrinsics_from_fov",
    "look_rotation",
    "sample_intrinsics",
    "write_scene",
]
