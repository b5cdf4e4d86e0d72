"""Capture checks: why depth and meshes from a scene may be poor, said before the user waits for them.

:func:`check_scene` compares a scene (a converted phone capture, a video with poses, a dataset scene) with what the
weights were trained on and returns one :class:`CaptureCheck` per aspect, each with what to do:

* **field of view** — the horizontal FOV against the training cameras' range (the provenance's training data:
  the synthetic generator's 55–70° for the bundled weights);
* **image size** — smaller than the network input (upsampled), or another aspect ratio (stretched);
* **depth range** (with depth) — depth nearer than the network's nearest plane, or beyond the fusion's max depth;
* **keyframes** — how many the online keyframe buffer selects (too few: nothing or little to fuse);
* **baseline** — the pose distance between keyframes and their measurement frames against the training pairs'
  ``min_pose_distance … max_pose_distance`` (provenance);
* **pose convention** (with depth) — the depth of one view reprojected into another with the poses must agree with
  that view's depth (:func:`depth_agreement`); when the poses fit only after flipping the camera's y/z axes (ARKit /
  OpenGL axes read as OpenCV) or after inverting them (world-to-camera read as camera-to-world), it says so.

``videomvs reconstruct`` prints them, ``videomvs convert --check`` too; :func:`format_checks` gives the lines.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from videomvs.keyframes import KeyframeEvent, pose_distance_np, simulate_keyframes

Status = Literal["ok", "warn", "info"]
FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])
AGREEMENT_TOLERANCE = 0.02
"""Relative depth difference under which a reprojected pixel agrees with the other view's depth (tight: on smooth
surfaces a wrong pose convention still lands on similar depth, off by a few per cent)."""
PAIR_DISTANCE = (0.2, 0.4)
"""Pose distances (:func:`videomvs.keyframes.pose_distance_np`) of the view pairs compared: at least the first,
as close to the second as the capture allows (small baselines cannot tell a wrong convention apart)."""
GOOD_AGREEMENT = 0.5
"""Fraction of co-visible pixels that must agree for the poses to be taken as consistent with the depth."""


@dataclass(frozen=True)
class CaptureCheck:
    """One check: ``name`` (e.g. ``"field of view"``), ``status`` ok/warn/info and a one-line ``message``."""

    name: str
    status: Status
    message: str

    def line(self) -> str:
        """``"WARN field of view: ..."`` (``ok``, ``WARN`` or ``info`` first)."""
        return f"{'WARN' if self.status == 'warn' else self.status:<4} {self.name}: {self.message}"


@dataclass(frozen=True)
class TrainingEnvelope:
    """What the weights saw in training: horizontal FOV (degrees), network input ``(w, h)``, the depth planes'
    range (m), the training pairs' pose distances, and where the numbers come from."""

    hfov_deg: tuple[float, float]
    input_size: tuple[int, int]
    depth_range: tuple[float, float]
    pose_distance: tuple[float, float]
    source: str


def training_envelope(meta: Mapping[str, Any] | None) -> TrainingEnvelope:
    """The training envelope from a weights file's metadata (:func:`videomvs.weights.read_metadata`).

    Args:
        meta: the metadata, or None for the bundled fusion weights'.

    Returns:
        The envelope; values the provenance lacks fall back to the project's training defaults.
    """
    from videomvs.synthetic.intrinsics import HFOV_RANGE_DEG
    from videomvs.weights import network_input_size, read_metadata, resolve_weights

    if meta is None:
        meta = read_metadata(resolve_weights(None, None)[0])
    arch = meta.get("arch") or {}
    prov = meta.get("provenance") or {}
    data = (prov.get("config") or {}).get("data") or {}
    pose = (float(data.get("min_pose_distance", 0.125)), float(data.get("max_pose_distance", 0.325)))
    if data.get("synthetic_train"):
        hfov, source = tuple(HFOV_RANGE_DEG), f"{prov.get('source', 'weights')}: synthetic training scenes"
    else:  # the official weights: ScanNet's colour camera (about 58° at 640×480)
        hfov, source = (50.0, 65.0), f"{prov.get('source', 'weights')}: ScanNet-like cameras (assumed)"
    depth = (float(arch.get("min_depth") or 0.25), float(arch.get("max_depth") or 20.0))
    return TrainingEnvelope(hfov, network_input_size(meta), depth, pose, source)


# ----------------------------------------------------------------------------------------------------------------
def depth_agreement(depth_a: np.ndarray, depth_b: np.ndarray, K_33: np.ndarray, world_T_a: np.ndarray,
                    world_T_b: np.ndarray, tolerance: float = AGREEMENT_TOLERANCE, stride: int = 1
                    ) -> float | None:
    """Fraction of view A's depth pixels that, moved into view B with the poses, agree with B's depth.

    Each valid pixel of A is lifted with its depth, transformed by ``inv(world_T_b) @ world_T_a`` and projected
    with K; it agrees when its depth in B is within ``tolerance`` (relative) of B's depth at the nearest pixel.

    Args:
        depth_a, depth_b: (H, W) depth in metres (0 = no value).
        K_33: (3, 3) intrinsics of both views.
        world_T_a, world_T_b: (4, 4) camera-to-world poses (OpenCV axes).
        tolerance: relative depth difference accepted.
        stride: use every ``stride``-th pixel of A (speed).

    Returns:
        The agreeing fraction of the pixels that land in B in front of it on a valid depth, or None when fewer
        than 20 do (no overlap).
    """
    import torch

    from videomvs.geometry.camera import backproject_depth, project_points, transform_points

    da = np.asarray(depth_a, np.float64)[::stride, ::stride]
    K = np.array(K_33, np.float64)
    K[:2] /= stride  # pixel c of the strided map is pixel stride·c: fx, fy, cx, cy scale by 1/stride
    points = backproject_depth(torch.from_numpy(da)[None, None], torch.from_numpy(K)[None]).permute(0, 2, 3, 1)
    b_T_a = np.linalg.inv(world_T_b) @ world_T_a
    points_b = transform_points(torch.from_numpy(b_T_a)[None], points)
    uv = project_points(points_b, torch.from_numpy(np.asarray(K_33, np.float64))[None, None, None])[0].numpy()
    z = points_b[0, ..., 2].numpy()
    h, w = depth_b.shape
    u, v = np.round(uv[..., 0]).astype(np.int64), np.round(uv[..., 1]).astype(np.int64)
    ok = (da > 0) & (z > 1e-3) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d_b = np.zeros_like(z)
    d_b[ok] = np.asarray(depth_b, np.float64)[v[ok], u[ok]]
    ok &= d_b > 0
    if ok.sum() < 20:
        return None
    return float(np.mean(np.abs(z[ok] - d_b[ok]) <= tolerance * d_b[ok]))


def pose_agreement(depths: Sequence[np.ndarray], poses: Sequence[np.ndarray], K_33: np.ndarray,
                   pairs: Sequence[tuple[int, int]], stride: int = 1) -> float | None:
    """Median :func:`depth_agreement` over view pairs ``(a, b)`` (indices into ``depths``/``poses``); None if no
    pair overlaps."""
    values = [depth_agreement(depths[a], depths[b], K_33, poses[a], poses[b], stride=stride) for a, b in pairs]
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


# ----------------------------------------------------------------------------------------------------------------
def _fov_check(K: np.ndarray, size: tuple[int, int], env: TrainingEnvelope) -> CaptureCheck:
    hfov = math.degrees(2 * math.atan(size[0] / 2 / K[0, 0]))
    lo, hi = env.hfov_deg
    text = f"horizontal {hfov:.0f}° (the weights were trained on {lo:.0f}–{hi:.0f}°, {env.source})"
    if hfov > hi + 10:
        return CaptureCheck("field of view", "warn", text + ": wide-angle views give less accurate depth; record "
                            "with the main (1x) camera, not the ultra-wide, or crop (--predict.crop)")
    if hfov < lo - 10:
        return CaptureCheck("field of view", "warn", text + ": a narrow (zoomed) view sees little parallax; record "
                            "with the main (1x) camera without zoom")
    return CaptureCheck("field of view", "ok", text)


def _size_check(size: tuple[int, int], env: TrainingEnvelope) -> CaptureCheck:
    (w, h), (nw, nh) = size, env.input_size
    text = f"{w}x{h} images, network input {nw}x{nh}"
    if w < nw or h < nh:
        return CaptureCheck("image size", "warn", text + ": the images are upsampled (blurred); capture or convert "
                            "at a larger size (convert --size)")
    stretch = (w / h) / (nw / nh)
    if abs(stretch - 1) > 0.1:
        return CaptureCheck("image size", "warn", text + f": aspect {w / h:.2f} vs {nw / nh:.2f}, so the images are "
                            "stretched; pass --predict.crop to crop them to the network's aspect")
    return CaptureCheck("image size", "ok", text)


def _depth_check(values: np.ndarray, env: TrainingEnvelope, fuse_max_depth: float | None) -> CaptureCheck:
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    text = f"sensor depth 5–50–95 % = {p5:.2f}, {p50:.2f}, {p95:.2f} m"
    near = float(np.mean(values < env.depth_range[0]))
    if near > 0.05:
        return CaptureCheck("depth range", "warn", text + f": {100 * near:.0f} % is nearer than {env.depth_range[0]:g} m, "
                            "the network's nearest depth; hold the camera further from the surfaces")
    if fuse_max_depth is not None:
        far = float(np.mean(values > fuse_max_depth))
        if far > 0.2:
            return CaptureCheck("depth range", "warn", text + f": {100 * far:.0f} % lies beyond --fuse.max-depth "
                                f"{fuse_max_depth:g} m and will not be fused; pass --fuse.max-depth "
                                f"{math.ceil(p95):g}")
    if values.size and float(np.mean(values > env.depth_range[1])) > 0.05:
        return CaptureCheck("depth range", "warn", text + f": much lies beyond {env.depth_range[1]:g} m, the network's "
                            "farthest depth; scan closer")
    return CaptureCheck("depth range", "ok", text)


def wide_pairs(world_T_cam: np.ndarray, max_pairs: int = 12) -> list[tuple[int, int]]:
    """View pairs for the pose check: for frames spread over the capture, the later frame whose pose distance is
    nearest to ``PAIR_DISTANCE[1]`` (and at least ``PAIR_DISTANCE[0]``); pairs of consecutive valid frames when no
    frame moved that far."""
    valid = [i for i in range(len(world_T_cam)) if np.isfinite(world_T_cam[i]).all()]
    pairs = []
    for a in valid[:: max(1, len(valid) // max_pairs)]:
        later = [(abs(pose_distance_np(world_T_cam[a], world_T_cam[b])[2] - PAIR_DISTANCE[1]), b) for b in valid
                 if b > a and pose_distance_np(world_T_cam[a], world_T_cam[b])[2] >= PAIR_DISTANCE[0]]
        if later:
            pairs.append((a, min(later)[1]))
    return pairs[:max_pairs] or list(zip(valid, valid[1:]))[:max_pairs]


def keyframe_pairs(world_T_cam: np.ndarray, n_measurement: int) -> list[tuple[int, int]]:
    """``(keyframe, measurement frame)`` index pairs that the online keyframe buffer would use."""
    steps = simulate_keyframes(world_T_cam, n_measurement)
    return [(s.index, m) for s in steps if s.event is KeyframeEvent.KEYFRAME for m in s.measurement_indices]


def _keyframe_checks(world_T_cam: np.ndarray, n_measurement: int, env: TrainingEnvelope) -> list[CaptureCheck]:
    pairs = keyframe_pairs(world_T_cam, n_measurement)
    n_key = len({a for a, _ in pairs})
    n_valid = int(np.isfinite(world_T_cam).all(axis=(1, 2)).sum())
    text = f"{n_key} of {len(world_T_cam)} frames ({n_valid} with a pose) become keyframes"
    if n_key < 2:
        checks = [CaptureCheck("keyframes", "warn", text + ": too few to predict; move the camera (a keyframe needs "
                               "about 10 cm or 10° since the last) and record longer")]
    elif n_key < 10:
        checks = [CaptureCheck("keyframes", "warn", text + ": the mesh will be sparse; record longer, or thin less "
                               "(a smaller --frame-skip or a larger --max-fps)")]
    else:
        checks = [CaptureCheck("keyframes", "ok", text)]
    if pairs:
        dist = np.median([pose_distance_np(world_T_cam[a], world_T_cam[b])[2] for a, b in pairs])
        lo, hi = env.pose_distance
        text = f"median pose distance keyframe–measurement {dist:.3f} (trained on {lo:g}–{hi:g})"
        if dist < 0.5 * lo:
            checks.append(CaptureCheck("baseline", "warn", text + ": the views are too close for good depth; move "
                                       "the camera sideways while recording, not only turn it"))
        elif dist > 1.5 * hi:
            checks.append(CaptureCheck("baseline", "warn", text + ": the views are far apart; thin less (a smaller "
                                       "--frame-skip or a larger --max-fps) or move more slowly"))
        else:
            checks.append(CaptureCheck("baseline", "ok", text))
    return checks


def _pose_check(depths: list[np.ndarray], poses: list[np.ndarray], K: np.ndarray,
                pairs: list[tuple[int, int]], stride: int) -> CaptureCheck:
    given = pose_agreement(depths, poses, K, pairs, stride)
    if given is None:
        return CaptureCheck("pose convention", "info", "the views do not overlap; poses not checked against depth")
    text = f"{100 * given:.0f} % of the depth agrees across views"
    if given >= GOOD_AGREEMENT:
        return CaptureCheck("pose convention", "ok", text)
    flipped = pose_agreement(depths, [p @ FLIP_YZ for p in poses], K, pairs, stride) or 0.0
    inverted = pose_agreement(depths, [np.linalg.inv(p) for p in poses], K, pairs, stride) or 0.0
    if flipped >= GOOD_AGREEMENT and flipped > given:
        return CaptureCheck("pose convention", "warn", text + f" ({100 * flipped:.0f} % with the camera's y and z "
                            "axes flipped): the poses look like ARKit/OpenGL camera axes read as OpenCV; for a video "
                            "pass --pose-axes opengl")
    if inverted >= GOOD_AGREEMENT and inverted > given:
        return CaptureCheck("pose convention", "warn", text + f" ({100 * inverted:.0f} % with the poses inverted): "
                            "they look like world-to-camera transforms; the scene needs camera-to-world")
    return CaptureCheck("pose convention", "warn", text + ": poses and depth disagree (wrong axes, a scale that "
                        "is not metric, or depth not registered to the colour images); check the conversion")


def check_scene(scene: Any, meta: Mapping[str, Any] | None = None, *, n_measurement: int = 2,
                fuse_max_depth: float | None = None, max_depth_frames: int = 12) -> list[CaptureCheck]:
    """Every capture check for a scene.

    Args:
        scene: a :class:`videomvs.data.scene.Scene`.
        meta: the weights' metadata (default: the bundled fusion weights').
        n_measurement: measurement frames per keyframe (as ``predict --measurement-frames``).
        fuse_max_depth: the fusion's ``--max-depth`` (depth beyond it is reported), or None.
        max_depth_frames: depth maps read at most (spread over the scene).

    Returns:
        The checks in the order of the module docstring.
    """
    env = training_envelope(meta)
    checks = [_fov_check(scene.K, scene.image_size, env), _size_check(scene.image_size, env)]
    poses = np.asarray(scene.world_T_cam, np.float64)
    checks += _keyframe_checks(poses, n_measurement, env)
    if not scene.has_depth:
        checks.append(CaptureCheck("depth", "info", "no depth in the scene: depth range and pose convention not "
                                   "checked"))
        return checks
    pairs = wide_pairs(poses, max_pairs=max_depth_frames // 2)
    frames = sorted({i for pair in pairs for i in pair}) or [0]
    depths = {i: scene.depth(i) for i in frames}
    values = np.concatenate([d[d > 0].ravel()[::7] for d in depths.values()])
    if values.size == 0:
        checks.append(CaptureCheck("depth", "warn", "the depth maps hold no value; check the LiDAR confidence "
                                   "(--min-confidence 0 keeps every pixel)"))
        return checks
    checks.append(_depth_check(values, env, fuse_max_depth))
    stride = max(1, scene.image_size[0] // 160)
    index = {f: k for k, f in enumerate(frames)}
    checks.append(_pose_check([depths[f] for f in frames], [poses[f] for f in frames], scene.K,
                              [(index[a], index[b]) for a, b in pairs], stride))
    return checks


def format_checks(checks: Sequence[CaptureCheck]) -> str:
    """The checks as lines, warnings first (``"capture checks: all ok"`` headed when none warns)."""
    warns = [c for c in checks if c.status == "warn"]
    head = f"capture checks: {len(warns)} warning(s)" if warns else "capture checks: all ok"
    ordered = warns + [c for c in checks if c.status != "warn"]
    return "\n".join([head] + ["  " + c.line() for c in ordered])
