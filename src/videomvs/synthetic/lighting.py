"""Lighting variety (the ``lighting`` option of the rooms world).

The rooms world's default light is evening-like: ceiling lamps, some floor and table lamps, a dim light inside each
window. :func:`vary_lighting` adds what real captures also show:

* **daylight through the windows** (70 % of rooms with windows): a directional sun, 15–55° high, shining in
  through one of the windows (the walls cast its shadow, so it lights patches of floor and furniture; the renderer
  shadows the two brightest lights with this option);
* **more lamps**: 1–3 extra point lights in the room (warm or cool, 0.8–2.2 m high);
* **dark rooms** (25 %): ambient light × 0.2–0.5 and every light but one × 0.3–0.6 (the auto-exposure then raises
  the gain, and the sensor noise grows with it);
* and the ambient level of every room × 0.6–1.4.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from videomvs.synthetic.meshes import rotation_z
from videomvs.synthetic.procedural import DirectionalLight, PointLight


def _sun(b, rng: np.random.Generator) -> DirectionalLight | None:
    """A sun shining in through one of the room's windows, or None without windows."""
    windows = [p for p in b.placements.values() if p[4] == "window"]
    if not windows or rng.uniform() >= 0.7:
        return None
    _model, _centre, _z, yaw, _kind = windows[int(rng.integers(len(windows)))]
    outward = rotation_z(yaw)[:2, :2] @ np.array([0.0, 1.0])  # the model's front (−y) faces the room
    azimuth = math.atan2(outward[1], outward[0]) + float(rng.uniform(-0.9, 0.9))
    elevation = math.radians(float(rng.uniform(15.0, 55.0)))
    direction = (math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                 math.sin(elevation))
    colour = tuple(float(c) for c in np.array([1.0, 0.96, 0.88]) + rng.uniform(-0.04, 0.04, 3))
    return DirectionalLight(direction, float(rng.uniform(1.0, 3.0)), colour)


def _extra_lamps(b, plan, rng: np.random.Generator) -> None:
    """1–3 point lights inside the floor plan."""
    for _ in range(int(rng.integers(1, 4))):
        x0, y0, x1, y1 = plan.floor_rects[int(rng.integers(len(plan.floor_rects)))]
        p = (float(rng.uniform(x0 + 0.3, x1 - 0.3)), float(rng.uniform(y0 + 0.3, y1 - 0.3)),
             float(rng.uniform(0.8, 2.2)))
        warm = rng.uniform() < 0.7
        colour = np.array([1.0, 0.88, 0.7] if warm else [0.85, 0.92, 1.0]) + rng.uniform(-0.05, 0.05, 3)
        b.add_light(PointLight(p, float(rng.uniform(0.2, 0.6)), tuple(float(c) for c in colour),
                               float(rng.uniform(1.5, 3.0))))


def vary_lighting(b, plan, height: float, rng: np.random.Generator,
                  ambient: tuple[float, float, float]) -> tuple[float, float, float]:
    """Add sunlight and lamps, sometimes darken the room (module docstring).

    Args:
        b: the rooms generator's builder (its lights are changed in place).
        plan: the floor plan.
        height: ceiling height (m).
        rng: the option's own random stream.
        ambient: the room's ambient light (linear RGB).
    Returns:
        The new ambient light.
    """
    sun = _sun(b, rng)
    if sun is not None:
        b.add_light(sun)
    _extra_lamps(b, plan, rng)
    level = float(rng.uniform(0.6, 1.4))
    if rng.uniform() < 0.25:  # a dark room: one light stays as it is
        level *= float(rng.uniform(0.2, 0.5))
        keep = int(rng.integers(len(b.lights))) if b.lights else -1
        for k, light in enumerate(b.lights):
            if k != keep:
                scale = float(rng.uniform(0.3, 0.6))
                b.lights[k] = dataclasses.replace(light, intensity=light.intensity * scale)
    return tuple(float(a * level) for a in ambient)
