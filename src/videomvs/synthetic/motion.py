"""Hand-held and head-mounted camera motion (the ``handheld`` world option).

Real indoor captures are walked, not scanned: 0.3–1.2 m/s while moving, pans of up to about 60°/s, a little roll
and shake, and, for head-mounted devices (HoloLens), a higher camera that bobs with the steps. A
:class:`MotionProfile` carries those numbers; :func:`~videomvs.synthetic.trajectory.generate_trajectory` reads
them (pan rate limit, roll, shake) and lets the profile adjust the camera positions (height, bob).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Walking speed range (m/s) of the ``handheld`` option while moving.
WALKING_SPEED = (0.3, 1.2)
#: Largest rotation rate (degrees per second) the pans of the ``handheld`` option aim at.
MAX_ROTATION_DEG_S = 60.0
#: Pans follow a smoothstep whose peak rate is this times the mean rate.
SMOOTHSTEP_PEAK = 1.5


@dataclass(frozen=True)
class MotionProfile:
    """How a person carries the camera.

    Attributes:
        style: ``"handheld"`` (phone in hand) or ``"head"`` (head-mounted).
        max_rotation_deg_s: peak pan rate (degrees per second).
        roll_std_deg: standard deviation of the slow roll (degrees).
        shake_deg: standard deviation of the fast shake of each angle (degrees).
        height_offset: metres added to the camera height (head-mounted cameras are higher).
        bob_m: vertical amplitude (metres) of the head bob at walking speed.
        step_hz: step frequency of the bob (Hz).
    """

    style: str
    max_rotation_deg_s: float
    roll_std_deg: float
    shake_deg: float
    height_offset: float
    bob_m: float
    step_hz: float

    def pan_rate(self) -> float:
        """The mean angular speed (rad/s) of a pan whose smoothstep peak is :attr:`max_rotation_deg_s`."""
        return math.radians(self.max_rotation_deg_s) / SMOOTHSTEP_PEAK

    def adjust_positions(self, positions_n3: np.ndarray, speeds_n: np.ndarray, fps: float) -> np.ndarray:
        """Camera positions with the profile's height offset and head bob.

        Args:
            positions_n3: (N, 3) camera centres (world, z up).
            speeds_n: (N,) walking speed (m/s) at each frame (the bob grows with it).
            fps: frame rate (Hz).
        Returns:
            (N, 3) new positions; heights stay in [1.0, 1.85] m.
        """
        out = np.array(positions_n3, dtype=np.float64, copy=True)
        t = np.arange(len(out)) / fps
        walking = np.clip(np.asarray(speeds_n, dtype=np.float64) / WALKING_SPEED[1], 0.0, 1.0)
        out[:, 2] += self.height_offset + self.bob_m * walking * np.sin(2 * math.pi * self.step_hz * t)
        out[:, 2] = np.clip(out[:, 2], 1.0, 1.85)
        return out


def draw_profile(rng: np.random.Generator) -> MotionProfile:
    """A hand-held (60 %) or head-mounted (40 %) profile with randomised roll, shake and bob.

    Args:
        rng: random generator (the option's own stream, so the room does not change with the option).
    Returns:
        The :class:`MotionProfile`.
    """
    if rng.uniform() < 0.6:
        return MotionProfile("handheld", MAX_ROTATION_DEG_S, float(rng.uniform(2.0, 5.0)),
                             float(rng.uniform(0.15, 0.4)), 0.0, float(rng.uniform(0.003, 0.01)),
                             float(rng.uniform(1.6, 2.2)))
    return MotionProfile("head", MAX_ROTATION_DEG_S, float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.05, 0.2)),
                         float(rng.uniform(0.1, 0.3)), float(rng.uniform(0.01, 0.025)), float(rng.uniform(1.6, 2.2)))
