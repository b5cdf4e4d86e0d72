"""Online keyframe selection and measurement-frame choice, as the official DeepVideoMVS ``KeyframeBuffer``.

A frame becomes a keyframe when its pose distance (:func:`pose_distance_np`) to the newest buffer entry is at
least ``keyframe_pose_distance`` (0.1). Keyframes go into a buffer of the last ``buffer_size`` (30). For a new
keyframe, every older buffer entry gets the penalty

    penalty = (R_measure − optimal_R)² + w · (t_measure − optimal_t)²,  w = 5 if t_measure < optimal_t else 1,

and the ``n = min(N, len(buffer) − 1)`` entries of lowest penalty are the measurement frames, in the order
``numpy.argpartition(penalties, n − 1)[:n]`` returns them (the order of the official index files). After more
than ``lost_after`` (30) consecutive frames without a finite pose the buffer is cleared: tracking is lost and the
caller must reset any fused state. The index-file format is :mod:`videomvs.formats.index_files` (described in
``docs/scenes.md``).
"""

from __future__ import annotations

import dataclasses
import enum
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from videomvs.formats.index_files import TRACKING_LOST_LINE, index_line

if TYPE_CHECKING:
    from videomvs.data.scene import Scene


@dataclass(frozen=True)
class KeyframeSettings:
    """Settings of the online keyframe buffer; the defaults are the official test configuration's. The one home of
    these values: the buffer, the online predictor, ``videomvs keyframes`` and adaptation's keyframe plan take
    them from here."""

    buffer_size: int = 30
    """Keyframes kept in the buffer (the oldest are dropped); at least 2."""
    keyframe_pose_distance: float = 0.1
    """Minimum combined pose distance to the newest keyframe for a new keyframe."""
    optimal_t: float = 0.15
    """Ideal baseline in metres between reference and measurement frames."""
    optimal_R: float = 0.0
    """Ideal rotation measure between reference and measurement frames."""
    lost_after: int = 30
    """Tracking is lost after more than this many consecutive frames without a finite pose."""

    def __post_init__(self) -> None:
        if self.buffer_size < 2:
            raise ValueError(f"buffer_size must be at least 2, got {self.buffer_size}")
        if self.lost_after < 0:
            raise ValueError(f"lost_after must be >= 0, got {self.lost_after}")

    def with_overrides(self, **overrides: Any) -> "KeyframeSettings":
        """These settings with some fields replaced (None values are ignored; unknown names are a TypeError)."""
        return dataclasses.replace(self, **{k: v for k, v in overrides.items() if v is not None})


def pose_distance_np(world_T_a: np.ndarray, world_T_b: np.ndarray) -> tuple[float, float, float]:
    """Official pose distance between two camera-to-world poses, in float64.

    With ``rel = inv(world_T_a) @ world_T_b`` (rotation R, translation t):
    ``t_measure = |t|``, ``R_measure = sqrt(2 (1 − min(3, tr R) / 3))``,
    ``combined = sqrt(t_measure² + R_measure²)``.

    Args:
        world_T_a, world_T_b: ``(4, 4)`` camera-to-world poses (finite).

    Returns:
        ``(combined, R_measure, t_measure)`` as floats (metres and a unitless rotation measure).
    """
    a = np.asarray(world_T_a, dtype=np.float64)
    b = np.asarray(world_T_b, dtype=np.float64)
    if a.shape != (4, 4) or b.shape != (4, 4):
        raise ValueError(f"poses must be 4×4, got {a.shape} and {b.shape}")
    rel = np.linalg.inv(a) @ b
    R_measure = np.sqrt(2.0 * (1.0 - min(3.0, np.trace(rel[:3, :3])) / 3.0))
    t_measure = np.linalg.norm(rel[:3, 3])
    combined = np.sqrt(t_measure**2 + R_measure**2)
    return float(combined), float(R_measure), float(t_measure)


def measurement_penalty(t_measure: float, R_measure: float, optimal_t: float = KeyframeSettings.optimal_t,
                        optimal_R: float = KeyframeSettings.optimal_R) -> float:
    """Official penalty of a measurement frame: ``|R − R*|² + w |t − t*|²``, ``w = 5`` below ``t*`` else 1."""
    t_diff = t_measure - optimal_t
    t_penalty = 5.0 * (abs(t_diff) ** 2.0) if t_diff < 0.0 else abs(t_diff) ** 2.0
    return float(abs(R_measure - optimal_R) ** 2.0 + t_penalty)


class KeyframeEvent(enum.Enum):
    """What :meth:`KeyframeBuffer.push` did with a frame."""

    FIRST = "first"
    """Finite pose, empty buffer: the frame opens the buffer; no prediction (there is no measurement frame)."""
    KEYFRAME = "keyframe"
    """Finite pose far enough from the newest entry: appended; predict a depth map for it."""
    NOT_KEYFRAME = "not_keyframe"
    """Finite pose too close to the newest entry: skipped."""
    POSE_MISSING = "pose_missing"
    """Non-finite pose, but not for long enough to call tracking lost: skipped."""
    TRACKING_LOST = "tracking_lost"
    """More than ``lost_after`` consecutive missing poses: the buffer was just cleared; reset fusion state."""
    STILL_LOST = "still_lost"
    """Still no pose, and the buffer is already empty."""


@dataclass
class BufferEntry:
    """One keyframe in the buffer: frame index, optional name, ``(4, 4)`` float64 pose, and caller data."""

    index: int
    name: str | None
    world_T_cam: np.ndarray
    payload: Any = None


class KeyframeBuffer:
    """The official online keyframe buffer.

    Args:
        settings: the :class:`KeyframeSettings` (default: the official ones).
        **overrides: single fields of them (``buffer_size``, ``keyframe_pose_distance``, ``optimal_t``,
            ``optimal_R``, ``lost_after``).
    Raises:
        ValueError: ``buffer_size`` below 2 or a negative ``lost_after``.
    """

    def __init__(self, settings: KeyframeSettings | None = None, **overrides: Any) -> None:
        self.settings = (settings or KeyframeSettings()).with_overrides(**overrides)
        self.buffer_size = int(self.settings.buffer_size)
        self.keyframe_pose_distance = float(self.settings.keyframe_pose_distance)
        self.optimal_t = float(self.settings.optimal_t)
        self.optimal_R = float(self.settings.optimal_R)
        self.lost_after = int(self.settings.lost_after)
        self._entries: deque[BufferEntry] = deque(maxlen=self.buffer_size)
        self._missing_count = 0

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def entries(self) -> list[BufferEntry]:
        """The buffer, oldest first (a copy of the list; the entries themselves are shared)."""
        return list(self._entries)

    @property
    def missing_count(self) -> int:
        """Number of consecutive frames without a finite pose so far."""
        return self._missing_count

    def clear(self) -> None:
        """Empty the buffer (the missing-pose counter is kept)."""
        self._entries.clear()

    def push(self, index: int, world_T_cam: np.ndarray, payload: Any = None, name: str | None = None) -> KeyframeEvent:
        """Offer the next frame to the buffer.

        Args:
            index: the frame index (kept in the entry).
            world_T_cam: ``(4, 4)`` camera-to-world pose; any NaN/inf entry means the pose is missing.
            payload: anything the caller wants back with the entry (e.g. an image or features).
            name: optional frame name (e.g. the image file name).

        Returns:
            The :class:`KeyframeEvent`; only ``KEYFRAME`` calls for a prediction.
        """
        pose = np.array(world_T_cam, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"world_T_cam must be 4×4, got shape {pose.shape}")
        if not np.isfinite(pose).all():
            self._missing_count += 1
            if self._missing_count > self.lost_after:
                if self._entries:
                    self._entries.clear()
                    return KeyframeEvent.TRACKING_LOST
                return KeyframeEvent.STILL_LOST
            return KeyframeEvent.POSE_MISSING
        self._missing_count = 0
        entry = BufferEntry(index=int(index), name=name, world_T_cam=pose, payload=payload)
        if not self._entries:
            self._entries.append(entry)
            return KeyframeEvent.FIRST
        combined, _, _ = pose_distance_np(pose, self._entries[-1].world_T_cam)
        if combined >= self.keyframe_pose_distance:
            self._entries.append(entry)
            return KeyframeEvent.KEYFRAME
        return KeyframeEvent.NOT_KEYFRAME

    def newest(self) -> BufferEntry:
        """The newest keyframe (the reference frame after a ``KEYFRAME`` event); IndexError if empty."""
        if not self._entries:
            raise IndexError("the keyframe buffer is empty")
        return self._entries[-1]

    def penalties(self) -> np.ndarray:
        """Penalty of every older entry against the newest one, oldest first: ``(len − 1,)`` float64."""
        entries = list(self._entries)
        if not entries:
            return np.zeros(0, dtype=np.float64)
        reference = entries[-1].world_T_cam
        out = []
        for entry in entries[:-1]:
            _, R_measure, t_measure = pose_distance_np(reference, entry.world_T_cam)
            out.append(measurement_penalty(t_measure, R_measure, self.optimal_t, self.optimal_R))
        return np.asarray(out, dtype=np.float64)

    def measurement_frames(self, n: int) -> list[BufferEntry]:
        """The measurement frames for the newest entry, in the official order.

        Args:
            n: requested number (at least 1); at most ``len(self) − 1`` are returned.

        Returns:
            The ``min(n, len − 1)`` older entries of lowest penalty, ordered as
            ``numpy.argpartition(penalties, n − 1)[:n]``; empty if the buffer has fewer than two entries.
        """
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        penalties = self.penalties()
        n = min(int(n), len(penalties))
        if n == 0:
            return []
        entries = list(self._entries)
        order = np.argpartition(penalties, n - 1)[:n]
        return [entries[int(i)] for i in order]


@dataclass(frozen=True)
class KeyframeStep:
    """One frame of a simulated run: its index, the event, and (for ``KEYFRAME``) the measurement indices."""

    index: int
    event: KeyframeEvent
    measurement_indices: tuple[int, ...] = ()


def simulate_keyframes(
    world_T_cam: np.ndarray,
    n_measurement: int,
    settings: KeyframeSettings | None = None,
    **overrides: Any,
) -> list[KeyframeStep]:
    """Run the keyframe buffer over a whole pose sequence.

    Args:
        world_T_cam: ``(N, 4, 4)`` camera-to-world poses (NaN/inf rows = tracking lost).
        n_measurement: requested measurement frames per keyframe.
        settings, **overrides: the buffer's :class:`KeyframeSettings` and single fields of them, as
            :class:`KeyframeBuffer`.

    Returns:
        One :class:`KeyframeStep` per frame.
    """
    world_T_cam = np.asarray(world_T_cam, dtype=np.float64)
    if world_T_cam.ndim != 3 or world_T_cam.shape[1:] != (4, 4):
        raise ValueError(f"world_T_cam must have shape (N, 4, 4), got {world_T_cam.shape}")
    buffer = KeyframeBuffer(settings, **overrides)
    steps = []
    for i, pose in enumerate(world_T_cam):
        event = buffer.push(i, pose)
        measurement: tuple[int, ...] = ()
        if event is KeyframeEvent.KEYFRAME:
            measurement = tuple(e.index for e in buffer.measurement_frames(n_measurement))
        steps.append(KeyframeStep(i, event, measurement))
    return steps


def keyframe_lines(
    scene_or_poses: "Scene | np.ndarray",
    n_measurement: int,
    *,
    names: Sequence[str] | None = None,
    **buffer_kwargs: Any,
) -> list[str]:
    """The lines of an official keyframe index file for a whole scene.

    Each keyframe gives ``"REF M1 M2 ..."`` (reference image name, then the measurement frame names in the
    official order, space separated); a loss of tracking gives ``"TRACKING LOST"``. The first frame after the
    start or after a loss opens the buffer and gives no line.

    Args:
        scene_or_poses: a :class:`videomvs.data.scene.Scene`, or ``(N, 4, 4)`` camera-to-world poses.
        n_measurement: requested measurement frames per keyframe (at least 1).
        names: frame names for a pose array (default: the scene's image names, or ``str(i)``).
        **buffer_kwargs: ``settings`` (:class:`KeyframeSettings`) and/or single fields of them (``buffer_size``,
            ``keyframe_pose_distance``, ``optimal_t``, ``optimal_R``, ``lost_after``).

    Returns:
        The lines, without newlines.
    """
    if isinstance(scene_or_poses, np.ndarray):
        poses = scene_or_poses
        frame_names = list(names) if names is not None else [str(i) for i in range(len(poses))]
    else:
        poses = scene_or_poses.world_T_cam
        frame_names = list(names) if names is not None else list(scene_or_poses.names)
    if len(frame_names) != len(poses):
        raise ValueError(f"{len(frame_names)} names for {len(poses)} poses")
    if n_measurement < 1:
        raise ValueError(f"n_measurement must be at least 1, got {n_measurement}")
    lines = []
    for step in simulate_keyframes(poses, n_measurement, **buffer_kwargs):
        if step.event is KeyframeEvent.TRACKING_LOST:
            lines.append(TRACKING_LOST_LINE)
        elif step.event is KeyframeEvent.KEYFRAME:
            lines.append(index_line(frame_names[step.index], [frame_names[j] for j in step.measurement_indices]))
    return lines
