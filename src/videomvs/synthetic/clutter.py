"""Clutter like real rooms (the ``clutter`` world option of the rooms world).

Real rooms are full of small things: tables covered with cups, books and electronics, crowded shelves, objects on
the floor by the walls and the furniture. :func:`add_clutter` adds them to a furnished room: the catalog's small
models, each scaled 0.7–1.4× and turned at random, packed onto the supports the room already has (at their
``dropOnTopElevation``, kept apart from each other and from what stands there) and onto the floor along walls and
furniture (footprints on the occupancy grid, so they never overlap furniture and the camera's free region stays).
Where the camera looks does not change (the clutter adds no points of interest).
"""

from __future__ import annotations

import math

import numpy as np

from videomvs.synthetic.meshes import rotation_z
from videomvs.synthetic.procedural import clearance_map, rect_xy

#: Scale range of clutter items (times their catalog size).
SCALE_RANGE = (0.7, 1.4)
#: Items per square metre of support surface (range).
DENSITY = (15.0, 40.0)
#: Most items on one support.
MAX_PER_SUPPORT = 20
#: Floor items sit where the free distance to walls and furniture is at most this (m).
FLOOR_NEAR = 0.5


def _small_models(index) -> list:
    """The catalog's small models that fit on a table (footprint ≤ 0.5 m, height ≤ 0.45 m)."""
    return [m for m in index.by_kind("small") if max(m.width, m.depth) <= 0.5 and m.height <= 0.45]


def _occupied_on(b, support_id: int, centre: np.ndarray, yaw: float, z_top: float) -> list[tuple[np.ndarray, float]]:
    """(local centre, radius) of the items already standing on the support (placed at height ``z_top``)."""
    inv = rotation_z(-yaw)[:2, :2]
    out = []
    for oid, (model, c, z, _yaw, kind) in b.placements.items():
        if oid != support_id and kind in ("small", "table_lamp") and abs(z - z_top) < 1e-6:
            out.append((inv @ (c - centre), 0.5 * math.hypot(model.width, model.depth)))
    return out


def free_spot(model, item, scale: float, inside: bool, placed: list[tuple[np.ndarray, float]],
              rng: np.random.Generator) -> np.ndarray | None:
    """A random free position for ``item`` (scaled by ``scale``) on the support ``model``, or None.

    Args:
        model, item: catalog models (``width``, ``depth``, ``height`` in metres): the support and what goes on it.
        scale: the item's scale; inside: the support is a shelf inside the piece (items taller than
            :data:`videomvs.synthetic.rooms.SHELF_GAP` do not fit).
        placed: ``(position, radius)`` of what is already on the support, in its frame; the new one is appended.
        rng: draws the position (two uniforms, only when the item fits the footprint).
    Returns:
        (2,) position in the support's frame, kept inside its footprint and clear of ``placed``; None when the item
        does not fit or the drawn spot is taken.
    """
    from videomvs.synthetic.rooms import SHELF_GAP

    radius = 0.5 * scale * math.hypot(item.width, item.depth)
    hx, hy = 0.5 * model.width - radius - 0.01, 0.5 * model.depth - radius - 0.01
    if hx <= 0 or hy <= 0 or (inside and scale * item.height > SHELF_GAP):
        return None
    local = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy)])
    if any(np.linalg.norm(local - p) < radius + r for p, r in placed):
        return None
    placed.append((local, radius))
    return local


def _fill_support(b, rng: np.random.Generator, smalls: list, support_id: int, support) -> None:
    """Pack items onto one support (its top, or the shelf inside it at ``dropOnTopElevation``)."""
    model, centre, z, yaw, _kind = support
    top = model.drop_on_top
    if top is None or top <= 0.05:
        return
    inside = top < model.height - 0.05
    placed = _occupied_on(b, support_id, centre, yaw, z + top)
    area = model.width * model.depth
    wanted = min(int(area * rng.uniform(*DENSITY)), MAX_PER_SUPPORT)
    for _ in range(4 * wanted):
        if wanted <= 0:
            break
        item = smalls[int(rng.integers(len(smalls)))]
        scale = float(rng.uniform(*SCALE_RANGE))
        local = free_spot(model, item, scale, inside, placed, rng)
        if local is None:
            continue
        pos = centre + rotation_z(yaw)[:2, :2] @ local
        b.add_model(item, pos, z + top, float(rng.uniform(-math.pi, math.pi)), "small", scale)
        wanted -= 1


def _fill_floor(b, plan, rng: np.random.Generator, smalls: list) -> None:
    """Items on the floor close to walls and furniture (footprints occupied on the plan's grid)."""
    from videomvs.synthetic.rooms import CELL

    lx, ly = plan.size
    wanted = int(round(plan.area * rng.uniform(0.3, 0.9)))
    near = clearance_map(plan.occupied, CELL)
    for _ in range(8 * wanted):
        if wanted <= 0:
            break
        item = smalls[int(rng.integers(len(smalls)))]
        scale = float(rng.uniform(*SCALE_RANGE))
        radius = 0.5 * scale * math.hypot(item.width, item.depth)
        centre = np.array([rng.uniform(radius, lx - radius), rng.uniform(radius, ly - radius)])
        ix, iy = min(int(centre[0] / CELL), plan.nx - 1), min(int(centre[1] / CELL), plan.ny - 1)
        if not radius + 0.02 <= near[iy, ix] <= FLOOR_NEAR:
            continue
        yaw = float(rng.uniform(-math.pi, math.pi))
        corners = rect_xy(centre[0], centre[1], 0.5 * scale * item.width, 0.5 * scale * item.depth, yaw)
        if plan.try_occupy(corners):
            b.add_model(item, centre, scale * item.elevation, yaw, "small", scale)
            wanted -= 1


def add_clutter(b, plan, height: float, rng: np.random.Generator) -> None:
    """Add clutter to a furnished room (see the module docstring).

    Args:
        b: the rooms generator's builder (``videomvs.synthetic.rooms._Builder``).
        plan: its floor plan (``videomvs.synthetic.rooms._Plan``).
        height: ceiling height (m).
        rng: the option's own random stream.
    """
    smalls = _small_models(b.index)
    if not smalls:
        return
    n_targets = len(b.targets)
    from videomvs.synthetic.rooms import SUPPORTS

    supports = [(oid, p) for oid, p in list(b.placements.items()) if p[4] in SUPPORTS]
    for oid, support in supports:
        _fill_support(b, rng, smalls, oid, support)
    _fill_floor(b, plan, rng, smalls)
    del b.targets[n_targets:]
