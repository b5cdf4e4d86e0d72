"""Procedural, seamlessly tiling surface textures and their mip-maps.

Every texture is a ``T×T×3`` float32 RGB image in [0, 1] that tiles periodically (all patterns are built from
periodic functions, FFT-filtered noise, or polygons drawn at their wrapped positions), so a surface can sample
it at metric coordinates ``(u, v) / texel_size`` modulo ``T`` without seams. Patterns: multi-scale ``1/f^β``
noise mapped through a colour palette, stripes, (rotated) checkers, random polygons and smooth gradients, mixed
with each other, plus fine grain and colour variation; *weak* textures are nearly uniform colours with a faint
low-frequency variation (hard for stereo, as painted walls are).
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

PATTERNS: tuple[str, ...] = ("noise", "stripes", "checker", "polygons", "gradient")


def random_color(rng: np.random.Generator, *, saturation: tuple[float, float] = (0.05, 0.8),
                 value: tuple[float, float] = (0.25, 0.95)) -> np.ndarray:
    """A random RGB colour (3,) float32 in [0, 1], drawn in HSV."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(*saturation)
    v = rng.uniform(*value)
    return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32)


def periodic_noise(rng: np.random.Generator, size: int, beta: float, *, min_period: float = 2.0,
                   channels: int | None = None) -> np.ndarray:
    """Zero-mean, unit-std tiling noise with amplitude spectrum ``f^-β`` (multi-scale for β ≈ 1–2).

    Args:
        rng: random generator.
        size: side ``T`` in texels.
        beta: spectral slope (larger = smoother).
        min_period: shortest period in texels kept (higher frequencies are cut, against aliasing).
        channels: None for one (T, T) field, or C for C independent fields (C, T, T).
    Returns:
        (T, T) or (C, T, T) float32, each field normalised separately.
    """
    shape = (size, size) if channels is None else (channels, size, size)
    white = rng.standard_normal(shape, dtype=np.float32)
    spectrum = np.fft.rfft2(white)
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = np.inf
    gain = f ** (-beta)
    gain[f > 1.0 / min_period] = 0.0
    noise = np.fft.irfft2(spectrum * gain, s=(size, size))
    noise -= noise.mean(axis=(-2, -1), keepdims=True)
    noise /= noise.std(axis=(-2, -1), keepdims=True) + 1e-12
    return noise.astype(np.float32)


def _palette(rng: np.random.Generator, t: np.ndarray, n_colors: int) -> np.ndarray:
    """Map ``t`` in [0, 1] (T, T) through a piecewise-linear gradient of ``n_colors`` random colours → (T, T, 3)."""
    colors = np.stack([random_color(rng) for _ in range(n_colors)])
    stops = np.linspace(0.0, 1.0, n_colors)
    out = np.empty(t.shape + (3,), dtype=np.float32)
    for c in range(3):
        out[..., c] = np.interp(t, stops, colors[:, c])
    return out


def _integer_direction(rng: np.random.Generator, max_k: int) -> tuple[int, int]:
    """A random non-zero integer wave vector (kx, ky) with |k| ≤ max_k (integer ⇒ the wave tiles)."""
    while True:
        kx, ky = (int(v) for v in rng.integers(-max_k, max_k + 1, size=2))
        if (kx, ky) != (0, 0):
            return kx, ky


def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    return xs / size, ys / size  # in [0, 1): one texture period


def _square_wave(phase: np.ndarray, sharpness: float) -> np.ndarray:
    """Smoothed square wave in [0, 1] of ``phase`` (radians); ``sharpness`` ~ 1 (sine) … 20 (hard edges)."""
    return 0.5 + 0.5 * np.tanh(sharpness * np.sin(phase)) / np.tanh(sharpness)


def _noise_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    noise = periodic_noise(rng, size, beta=rng.uniform(0.8, 1.8))
    t = 1.0 / (1.0 + np.exp(-noise * rng.uniform(0.8, 2.5)))
    return _palette(rng, t, int(rng.integers(2, 4)))


def _stripes_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    xs, ys = _grid(size)
    kx, ky = _integer_direction(rng, int(rng.integers(2, 16)))
    phase = 2 * np.pi * (kx * xs + ky * ys) + rng.uniform(0, 2 * np.pi)
    t = _square_wave(phase, rng.uniform(1.0, 12.0))
    return _palette(rng, t, 2)


def _checker_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    xs, ys = _grid(size)
    kx, ky = _integer_direction(rng, int(rng.integers(2, 10)))
    sharp = rng.uniform(3.0, 15.0)
    a = np.tanh(sharp * np.sin(2 * np.pi * (kx * xs + ky * ys)))
    b = np.tanh(sharp * np.sin(2 * np.pi * (-ky * xs + kx * ys)))
    t = 0.5 + 0.5 * a * b
    return _palette(rng, t, 2)


def _polygons_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    canvas = np.empty((size, size, 3), dtype=np.uint8)
    canvas[:] = (random_color(rng) * 255).astype(np.uint8)
    n_polys = int(rng.integers(8, 50))
    for _ in range(n_polys):
        n_vertices = int(rng.integers(3, 8))
        centre = rng.uniform(0, size, size=2)
        radius = rng.uniform(0.02, 0.25) * size
        angles = np.sort(rng.uniform(0, 2 * np.pi, size=n_vertices))
        radii = radius * rng.uniform(0.4, 1.0, size=n_vertices)
        pts = centre + np.stack([np.cos(angles) * radii, np.sin(angles) * radii], axis=1)
        color = tuple(int(v) for v in (random_color(rng) * 255).astype(np.uint8))
        for dy in (-size, 0, size):  # wrapped copies: the pattern tiles
            for dx in (-size, 0, size):
                shifted = np.round((pts + (dx, dy)) * 16).astype(np.int32)  # 4 fractional bits
                cv2.fillPoly(canvas, [shifted], color, lineType=cv2.LINE_AA, shift=4)
    return canvas.astype(np.float32) / 255.0


def _gradient_pattern(rng: np.random.Generator, size: int) -> np.ndarray:
    xs, ys = _grid(size)
    kx, ky = _integer_direction(rng, 1)
    phase = (kx * xs + ky * ys + rng.uniform(0, 1)) % 1.0
    t = 1.0 - np.abs(2.0 * phase - 1.0)  # triangle wave: a ramp there and back, tiling
    t = t + 0.15 * periodic_noise(rng, size, beta=2.0)
    return _palette(rng, np.clip(t, 0.0, 1.0), int(rng.integers(2, 4)))


_PATTERN_FUNCS = {
    "noise": _noise_pattern,
    "stripes": _stripes_pattern,
    "checker": _checker_pattern,
    "polygons": _polygons_pattern,
    "gradient": _gradient_pattern,
}


def make_texture(rng: np.random.Generator, size: int, *, weak: bool = False, pattern: str | None = None) -> np.ndarray:
    """One random tiling texture.

    Args:
        rng: random generator.
        size: side ``T`` in texels (a power of two, ≥ 8).
        weak: nearly uniform colour with faint low-frequency variation (weakly textured surface).
        pattern: main pattern (one of :data:`PATTERNS`), or None to draw one.
    Returns:
        (T, T, 3) float32 RGB in [0, 1].
    """
    if size < 8 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two ≥ 8, got {size}")
    if weak:
        base = random_color(rng, saturation=(0.0, 0.35), value=(0.45, 0.95))
        amp = rng.uniform(0.01, 0.04)
        tex = base[None, None, :] * (1.0 + amp * periodic_noise(rng, size, beta=2.2)[..., None])
        return np.clip(tex, 0.0, 1.0).astype(np.float32)
    if pattern is None:
        pattern = PATTERNS[int(rng.integers(len(PATTERNS)))]
    if pattern not in _PATTERN_FUNCS:
        raise ValueError(f"unknown texture pattern {pattern!r}; expected one of {PATTERNS}")
    tex = _PATTERN_FUNCS[pattern](rng, size)
    if rng.uniform() < 0.5:  # overlay a second pattern
        other = PATTERNS[int(rng.integers(len(PATTERNS)))]
        alpha = rng.uniform(0.2, 0.6)
        tex = (1 - alpha) * tex + alpha * _PATTERN_FUNCS[other](rng, size)
    # colour variation (per channel, low frequency) and fine grain
    variation = rng.uniform(0.03, 0.15)
    tex = tex * (1.0 + variation * np.moveaxis(periodic_noise(rng, size, beta=2.0, channels=3), 0, -1))
    grain = rng.uniform(0.015, 0.07)
    tex = tex + grain * periodic_noise(rng, size, beta=0.3)[..., None]
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def mipmaps(texture_tt3: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    """Mip pyramid of a tiling texture by 2×2 box filtering: ``[T, T/2, …, min_size]`` sides.

    Level ``l`` texel ``j`` covers level-0 texels ``[j·2^l, (j+1)·2^l)``, so its centre is at level-0 coordinate
    ``j·2^l + (2^l − 1)/2``.

    Args:
        texture_tt3: (T, T, 3) float32, T a power of two.
        min_size: side of the coarsest level.
    Returns:
        list of (T_l, T_l, 3) float32 arrays.
    """
    levels = [np.asarray(texture_tt3, dtype=np.float32)]
    while levels[-1].shape[0] > min_size:
        t = levels[-1]
        levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
    return levels
