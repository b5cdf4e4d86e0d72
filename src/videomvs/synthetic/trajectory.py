"""Hand-held scanning trajectories inside a generated room.

Translation follows a smooth path through the free space of the room (waypoints with clearance, smoothed by
corner cutting) with a piecewise speed profile in ``speed_range`` (m/s), smoothed, including pauses. The view
direction holds on points of interest (object centres, walls, floor) and pans between them, sometimes fast,
with slow wander, a little roll and hand shake. Camera axes follow OpenCV (+x right, +y down, +z forward) and
the returned poses are ``world_T_cam`` (``docs/conventions.md``); the world is z-up.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from videomvs.synthetic.procedural import FreeSpace

if TYPE_CHECKING:
    from videomvs.synthetic.motion import MotionProfile

#: Minimum horizontal clearance (m) of waypoints and of the final smoothed path.
WAYPOINT_CLEARANCE = 0.5
PATH_CLEARANCE = 0.3
#: Range (m) of distances to the points the camera looks at when it picks a new one.
LOOK_DISTANCE = (1.0, 4.5)
#: Pitch range (degrees, positive = up).
PITCH_RANGE_DEG = (-55.0, 20.0)
CAMERA_HEIGHT = (1.0, 1.8)


def look_rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along ``(cos p cos y, cos p sin y, sin p)`` (z-up world).

    Args:
        yaw: heading in radians about world z (0 = +x).
        pitch: elevation in radians (positive = up).
        roll: rotation about the viewing direction in radians (positive turns the image clockwise).
    Returns:
        (3, 3) rotation whose columns are the camera's right, down and forward axes in world coordinates.
    """
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])  # forward × up, normalised
    down = np.cross(forward, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, forward], axis=1)


def smooth_noise(rng: np.random.Generator, n: int, sigma: float, std: float) -> np.ndarray:
    """(n,) Gaussian-filtered white noise (kernel std ``sigma`` samples) scaled to standard deviation ``std``."""
    sigma = max(sigma, 0.5)
    radius = int(math.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    white = rng.standard_normal(n + 2 * radius)
    out = np.convolve(white, kernel / np.sqrt((kernel ** 2).sum()), mode="valid")
    return out * std


def _segment_clear(free: FreeSpace, a: np.ndarray, b: np.ndarray, clearance: float) -> bool:
    n = max(int(np.linalg.norm(b[:2] - a[:2]) / 0.04), 1) + 1
    pts = a[None, :2] + np.linspace(0.0, 1.0, n)[:, None] * (b[:2] - a[:2])[None]
    return bool((free.at(pts) >= clearance).all())


def _waypoints(rng: np.random.Generator, free: FreeSpace, length: float) -> np.ndarray | None:
    ok = np.argwhere(free.clearance >= WAYPOINT_CLEARANCE + 0.1)
    if len(ok) == 0:
        return None
    iy, ix = ok[int(rng.integers(len(ok)))]
    z = rng.uniform(1.2, 1.6)
    points = [np.array([(ix + 0.5) * free.cell, (iy + 0.5) * free.cell, z])]
    heading = rng.uniform(-math.pi, math.pi)
    total = 0.0
    while total < length:
        placed = False
        for attempt in range(60):
            turn = rng.normal(0.0, math.radians(50)) if attempt < 30 else rng.uniform(-math.pi, math.pi)
            step = rng.uniform(0.5, 1.5) if attempt < 45 else rng.uniform(0.2, 0.5)
            h = heading + turn
            prev = points[-1]
            z = float(np.clip(prev[2] + rng.normal(0.0, 0.12), *CAMERA_HEIGHT))
            cand = np.array([prev[0] + step * math.cos(h), prev[1] + step * math.sin(h), z])
            if free.at(cand[None, :2])[0] >= WAYPOINT_CLEARANCE and \
                    _segment_clear(free, prev, cand, WAYPOINT_CLEARANCE - 0.05):
                points.append(cand)
                heading, total, placed = h, total + step, True
                break
        if not placed:
            if len(points) < 2:
                return None
            points.append(points[-2].copy())  # dead end: walk back
            total += float(np.linalg.norm(points[-1] - points[-2]))
            heading += math.pi
    return np.stack(points)


def _chaikin(points: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Corner-cutting subdivision (converges to a quadratic B-spline); keeps the end points."""
    for _ in range(iterations):
        a, b = points[:-1], points[1:]
        cut = np.empty((2 * len(a), points.shape[1]))
        cut[0::2] = 0.75 * a + 0.25 * b
        cut[1::2] = 0.25 * a + 0.75 * b
        points = np.concatenate([points[:1], cut, points[-1:]])
    return points


def _speed_profile(rng: np.random.Generator, n: int, fps: float, speed_range: tuple[float, float]) -> np.ndarray:
    speeds = np.empty(n)
    i = 0
    while i < n:
        if i > 0 and rng.uniform() < 0.15:  # pause
            v, duration = 0.0, rng.uniform(0.5, 2.0)
        else:
            v, duration = rng.uniform(*speed_range), rng.uniform(1.0, 4.0)
        k = max(int(round(duration * fps)), 1)
        speeds[i:i + k] = v
        i += k
    sigma = 0.25 * fps
    radius = int(math.ceil(3 * sigma))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    padded = np.pad(speeds, radius, mode="edge")
    return np.convolve(padded, kernel / kernel.sum(), mode="valid")


def _angles_to(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    d = q - p
    return math.atan2(d[1], d[0]), math.atan2(d[2], math.hypot(d[0], d[1]))


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def _pick_view(rng: np.random.Generator, p: np.ndarray, targets: np.ndarray, yaw: float | None,
               look_distance: tuple[float, float] = LOOK_DISTANCE) -> tuple[float, float]:
    pitch_lo, pitch_hi = (math.radians(a) for a in PITCH_RANGE_DEG)
    if len(targets):
        d = targets - p
        dist = np.linalg.norm(d, axis=1)
        pitch = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
        valid = (dist >= look_distance[0]) & (dist <= look_distance[1]) & (pitch >= pitch_lo) & (pitch <= pitch_hi)
        if valid.any():
            weights = valid.astype(np.float64)
            if yaw is not None:
                turn = np.abs((np.arctan2(d[:, 1], d[:, 0]) - yaw + math.pi) % (2 * math.pi) - math.pi)
                weights *= np.where(turn <= math.radians(110), 1.0, 0.15)
            j = int(rng.choice(len(targets), p=weights / weights.sum()))
            return _angles_to(p, targets[j])
    return float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(math.radians(-30), 0.0))


def generate_trajectory(rng: np.random.Generator, free: FreeSpace, targets: np.ndarray, n_frames: int, *,
                        fps: float = 30.0, speed_range: tuple[float, float] = (0.1, 0.5),
                        look_distance: tuple[float, float] = LOOK_DISTANCE,
                        motion: "MotionProfile | None" = None) -> np.ndarray:
    """A hand-held scanning trajectory.

    Args:
        rng: random generator.
        free: clearance map of the room (the camera keeps :data:`PATH_CLEARANCE` from walls and objects).
        targets: (M, 3) world points worth looking at.
        n_frames: number of poses.
        fps: frame rate (Hz) that speeds refer to.
        speed_range: (min, max) walking speed in m/s while moving (pauses have speed 0).
        look_distance: (min, max) distance in m of the points the camera picks to look at.
        motion: a hand-held or head-mounted :class:`~videomvs.synthetic.motion.MotionProfile` (the ``handheld``
            world option: pan rate limit, roll, shake, camera height and head bob), or None for the scanning
            motion described above.
    Returns:
        (n_frames, 4, 4) float64 ``world_T_cam``.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be ≥ 1, got {n_frames}")
    path = _camera_path(rng, free, n_frames / fps * speed_range[1] * 1.05 + 1.0)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    speeds = _speed_profile(rng, n_frames, fps, speed_range)
    s = np.concatenate([[0.0], np.cumsum(speeds[:-1] / fps)])
    s = np.minimum(s, arc[-1])
    positions = np.stack([np.interp(s, arc, path[:, i]) for i in range(3)], axis=1)
    yaw, pitch = _view_angles(rng, positions, targets, fps, look_distance, motion)

    yaw = yaw + smooth_noise(rng, n_frames, 0.8 * fps, math.radians(7.0))
    pitch = pitch + smooth_noise(rng, n_frames, 0.8 * fps, math.radians(3.5))
    pitch = np.clip(pitch, *(math.radians(a) for a in PITCH_RANGE_DEG))
    roll_deg, shake_deg = (2.5, 0.15) if motion is None else (motion.roll_std_deg, motion.shake_deg)
    roll = smooth_noise(rng, n_frames, 1.0 * fps, math.radians(roll_deg))
    shake = [smooth_noise(rng, n_frames, 0.05 * fps, math.radians(shake_deg)) for _ in range(3)]
    jitter = np.stack([smooth_noise(rng, n_frames, 0.1 * fps, 0.001) for _ in range(3)], axis=1)

    poses = np.zeros((n_frames, 4, 4))
    poses[:, 3, 3] = 1.0
    for i in range(n_frames):
        poses[i, :3, :3] = look_rotation(yaw[i] + shake[0][i], pitch[i] + shake[1][i], roll[i] + shake[2][i])
    poses[:, :3, 3] = positions + jitter
    if motion is not None:
        poses[:, :3, 3] = motion.adjust_positions(poses[:, :3, 3], speeds, fps)
    return poses


def _camera_path(rng: np.random.Generator, free: FreeSpace, length: float) -> np.ndarray:
    """A smoothed (Chaikin) random walk through the free space, about ``length`` m long: (N, 3) points. The
    smoothed path may cut a corner too close: up to 30 tries, the one with the most clearance kept."""
    path, best = None, -1.0
    for _ in range(30):
        way = _waypoints(rng, free, length)
        if way is None:
            continue
        smooth = _chaikin(way)
        clearance = float(free.at(smooth[:, :2]).min())
        if clearance > best:
            path, best = smooth, clearance
        if best >= PATH_CLEARANCE:
            break
    if path is None:
        raise RuntimeError("no free space for the camera in this room")
    return path


def _view_angles(rng: np.random.Generator, positions: np.ndarray, targets: np.ndarray, fps: float,
                 look_distance: tuple[float, float],
                 motion: "MotionProfile | None") -> tuple[np.ndarray, np.ndarray]:
    """The view direction along the path: hold, pan (sometimes fast), hold ... Returns (yaw, pitch), (N,) each,
    radians, before the hand's noise."""
    n_frames = len(positions)
    yaw = np.empty(n_frames)
    pitch = np.empty(n_frames)
    cur_yaw, cur_pitch = _pick_view(rng, positions[0], targets, None, look_distance)
    f = 0
    while f < n_frames:
        hold = max(int(round(rng.uniform(1.0, 3.5) * fps)), 1)
        yaw[f:f + hold], pitch[f:f + hold] = cur_yaw, cur_pitch
        f += hold
        if f >= n_frames:
            break
        new_yaw, new_pitch = _pick_view(rng, positions[f], targets, cur_yaw, look_distance)
        turn = float(np.clip(_wrap(new_yaw - cur_yaw), -math.radians(110), math.radians(110)))
        fast = rng.uniform() < 0.25
        rate = math.radians(180 if fast else 90)  # mean angular speed limit (rad/s)
        if motion is not None:
            rate = min(rate, motion.pan_rate())
        duration = max(rng.uniform(0.3, 0.6) if fast else rng.uniform(0.7, 1.6), abs(turn) / rate)
        k = max(int(round(duration * fps)), 1)
        w = (np.arange(1, k + 1) / k)[: n_frames - f]
        w = w * w * (3 - 2 * w)  # smoothstep
        yaw[f:f + len(w)] = cur_yaw + turn * w
        pitch[f:f + len(w)] = cur_pitch + (new_pitch - cur_pitch) * w
        cur_yaw, cur_pitch = cur_yaw + turn, new_pitch
        f += len(w)
    return yaw, pitch
