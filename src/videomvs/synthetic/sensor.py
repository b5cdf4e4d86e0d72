"""The camera and sensor of real captures (the ``sensor`` and ``rolling_shutter`` world options).

:class:`SensorModel` draws, per scene from its own random stream, what a phone or head-mounted camera adds between
the scene and the image, and applies it frame by frame:

* **motion blur** from the camera's own motion over the exposure time (4–25 ms, longer in darker rooms, at most
  0.9 / fps): the frame is rendered at several poses interpolated along the trajectory (translation linear,
  rotation along the geodesic) and averaged in linear light; the number of renders grows with the image motion
  (an estimate from the angular and linear speed), so still frames cost one render;
* optional **rolling shutter** (readout 15–33 ms): row ``r`` is exposed ``(r / (H − 1) − 0.5) · readout`` later
  than the frame's time stamp; it reuses the renders of the blur (rows take their own time window, linearly
  interpolated between the renders);
* **auto-exposure and white-balance drift**: slowly varying log gains (overall and per channel) and a per-scene
  white-balance cast;
* **vignetting**: ``1 − k·(r / r_corner)²`` in linear light, ``k`` in [0.15, 0.45];
* **sensor noise**: signal-dependent (shot) noise on top of the constant read noise ``noise_std``, stronger when
  the auto-exposure gain is high (dark rooms);
* **JPEG compression** at quality 60–95 (per scene, ±5 per frame).

The ground-truth depth is always the render at the frame's own pose: none of these effects touches it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from videomvs.synthetic.trajectory import smooth_noise

#: Exposure time range (s) before the darkness factor.
EXPOSURE_S = (0.004, 0.025)
#: Rolling-shutter readout time range (s).
READOUT_S = (0.015, 0.033)
#: Largest number of renders per frame for blur and rolling shutter.
MAX_RENDERS = 9
#: Image motion (pixels) one extra pair of renders covers.
PIXELS_PER_RENDER = 3.0


@dataclass
class SensorModel:
    """Per-scene sensor parameters (see the module docstring); build with :func:`draw_sensor`.

    Attributes:
        exposure_s: exposure time (s).
        readout_s: rolling-shutter readout time (s), 0 = global shutter.
        log_ae_n: (N,) per-frame log gain of the auto-exposure drift.
        log_wb_n3: (N, 3) per-frame log gains of the white balance (cast + drift).
        vignette_k: vignetting strength (0 = none).
        shot: shot-noise coefficient (variance in grey levels² per grey level).
        jpeg_quality_n: (N,) JPEG quality per frame (0 = no compression).
        blur: whether motion blur is simulated (the ``sensor`` option; rolling shutter alone renders no blur).
        photometric: whether the photometric effects (drift, vignetting, shot noise, JPEG) are applied.
    """

    exposure_s: float
    readout_s: float
    log_ae_n: np.ndarray
    log_wb_n3: np.ndarray
    vignette_k: float
    shot: float
    jpeg_quality_n: np.ndarray
    blur: bool
    photometric: bool


def draw_sensor(rng: np.random.Generator, n_frames: int, fps: float, *, sensor: bool, rolling_shutter: bool,
                darkness: float = 1.0) -> SensorModel:
    """Draw a scene's sensor.

    Args:
        rng: the option's own random stream.
        n_frames: frames of the scene.
        fps: frame rate (Hz).
        sensor: the ``sensor`` option (blur, drift, vignetting, shot noise, JPEG).
        rolling_shutter: the ``rolling_shutter`` option.
        darkness: the auto-exposure gain of the scene (> 1 = a dark room: longer exposure, more noise).
    Returns:
        The :class:`SensorModel`.
    """
    dark = float(np.clip(darkness, 0.5, 2.5))
    exposure = float(rng.uniform(*EXPOSURE_S)) * dark
    exposure = min(exposure, 0.9 / fps, 0.033)
    readout = float(rng.uniform(*READOUT_S)) if rolling_shutter else 0.0
    log_ae = smooth_noise(rng, n_frames, 2.0 * fps, float(rng.uniform(0.05, 0.15)))
    cast = rng.normal(0.0, 0.04, 3)
    drift = np.stack([smooth_noise(rng, n_frames, 3.0 * fps, 0.02) for _ in range(3)], axis=1)
    quality = int(rng.integers(60, 96))
    jpeg = np.clip(quality + rng.integers(-5, 6, n_frames), 40, 98)
    return SensorModel(exposure_s=exposure if sensor else 0.0, readout_s=readout, log_ae_n=log_ae,
                       log_wb_n3=cast[None, :] + drift, vignette_k=float(rng.uniform(0.15, 0.45)),
                       shot=float(rng.uniform(0.05, 0.4)) * dark, jpeg_quality_n=jpeg.astype(np.int64),
                       blur=sensor, photometric=sensor)


def interpolate_pose(world_T_cam: np.ndarray, f: float) -> np.ndarray:
    """The pose at fractional frame index ``f`` (clamped to the sequence): translation linear, rotation along the
    geodesic between the two neighbouring frames.

    Args:
        world_T_cam: (N, 4, 4) camera-to-world poses.
        f: fractional frame index.
    Returns:
        (4, 4) float64 rigid pose (exactly ``world_T_cam[i]`` at an integer ``f = i``).
    """
    n = len(world_T_cam)
    f = float(np.clip(f, 0.0, n - 1))
    i0 = int(math.floor(f))
    a = f - i0
    if a == 0.0 or i0 + 1 >= n:
        return np.array(world_T_cam[i0], dtype=np.float64, copy=True)
    T0, T1 = np.asarray(world_T_cam[i0], np.float64), np.asarray(world_T_cam[i0 + 1], np.float64)
    rvec, _ = cv2.Rodrigues(T0[:3, :3].T @ T1[:3, :3])
    dR, _ = cv2.Rodrigues(a * rvec)
    out = np.eye(4)
    out[:3, :3] = T0[:3, :3] @ dR
    out[:3, 3] = (1.0 - a) * T0[:3, 3] + a * T1[:3, 3]
    return out


def image_motion_px(world_T_cam: np.ndarray, i: int, fps: float, focal_px: float, duration_s: float) -> float:
    """Estimated image motion (pixels) over ``duration_s`` around frame ``i``: angular speed × focal length plus
    linear speed × focal length at 1 m (from the neighbouring frames)."""
    n = len(world_T_cam)
    a, b = max(i - 1, 0), min(i + 1, n - 1)
    if a == b:
        return 0.0
    Ta, Tb = np.asarray(world_T_cam[a], np.float64), np.asarray(world_T_cam[b], np.float64)
    rvec, _ = cv2.Rodrigues(Ta[:3, :3].T @ Tb[:3, :3])
    dt = (b - a) / fps
    omega = float(np.linalg.norm(rvec)) / dt
    speed = float(np.linalg.norm(Tb[:3, 3] - Ta[:3, 3])) / dt
    return focal_px * (omega + speed / 1.0) * duration_s


def render_times(model: SensorModel, motion_px: float) -> np.ndarray:
    """(M,) render times (s, relative to the frame's stamp), M odd, symmetric, 0 in the middle."""
    window = model.exposure_s + model.readout_s
    if window <= 0.0:
        return np.zeros(1)
    m = 2 * int(math.ceil(motion_px / (2 * PIXELS_PER_RENDER))) + 1
    if model.readout_s > 0.0:
        m = max(m, 3)
    m = min(m, MAX_RENDERS)
    return np.zeros(1) if m == 1 else np.linspace(-0.5 * window, 0.5 * window, m)


def row_weights(model: SensorModel, times_m: np.ndarray, height: int, samples: int = 16) -> np.ndarray:
    """(H, M) weights of the renders for each image row: each row integrates its own exposure window (shifted by
    the rolling-shutter readout), linearly interpolated between the render times; rows sum to 1."""
    m = len(times_m)
    if m == 1:
        return np.ones((height, 1))
    rows = (np.arange(height) / max(height - 1, 1) - 0.5) * model.readout_s
    sub = ((np.arange(samples) + 0.5) / samples - 0.5) * model.exposure_s
    t = np.clip(rows[:, None] + sub[None, :], times_m[0], times_m[-1])  # (H, S)
    pos = (t - times_m[0]) / (times_m[1] - times_m[0])
    i0 = np.minimum(np.floor(pos).astype(int), m - 2)
    frac = pos - i0
    w = np.zeros((height, m))
    r = np.repeat(np.arange(height)[:, None], samples, axis=1)
    np.add.at(w, (r, i0), 1.0 - frac)
    np.add.at(w, (r, i0 + 1), frac)
    return w / samples


def vignette_hw(model: SensorModel, width: int, height: int) -> torch.Tensor:
    """(H, W, 1) float32 multiplier of the gamma-2 image: ``sqrt(1 − k·(r / r_corner)²)``."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = ((u - 0.5 * (width - 1)) ** 2 + (v - 0.5 * (height - 1)) ** 2) / (
        (0.5 * (width - 1)) ** 2 + (0.5 * (height - 1)) ** 2)
    return torch.from_numpy(np.sqrt(1.0 - model.vignette_k * r2).astype(np.float32))[:, :, None]


def jpeg_roundtrip(image_hw3: np.ndarray, quality: int) -> np.ndarray:
    """Encode an (H, W, 3) uint8 RGB image as JPEG at ``quality`` and decode it (libjpeg: deterministic)."""
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(image_hw3[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[:, :, ::-1])
