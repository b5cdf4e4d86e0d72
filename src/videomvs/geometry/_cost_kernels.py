"""Numba kernels of the fused plane-sweep cost volume (CPU): warp + dot product without warped features.

For reference pixel ``(x, y)``, measurement frame ``m`` and plane ``d`` the source position is
``q = A_m·(x, y, 1) + b_m / depth_d`` (``A = K R K⁻¹``, ``b = K t``, ``[R|t] = src_T_ref``), divided as
``q_xy / (q_z + 1e-8)`` and scaled per axis by ``scale_xy`` to the ``grid_sample(align_corners=True)`` pixel
position. The cost is ``Σ_m Σ_k w_k ⟨ref(x, y), src_m(corner_k)⟩ / (C·M)`` over the four bilinear corners inside the
image (zero padding), i.e. exactly ``grid_sample`` + dot product + mean, without the C×D×H×W warped tensor.
Coordinates are computed in float64. Features are NHWC (channels last, contiguous), the cost volume BHWD.

The backward pass returns the gradients of both feature maps; the scatter into the source features is accumulated
in ``N_CHUNKS`` private buffers (fixed, independent of the thread count) that are summed in a fixed order, so that
gradients are deterministic.
"""

from __future__ import annotations

import math

import numpy as np

from videomvs.geometry._numba import numba  # the work-queue threading layer (see that module)

N_CHUNKS = 4
"""Private scatter buffers of the backward pass (deterministic for any number of threads)."""


@numba.njit(inline="always")
def _positions(A, b, inv_depths, x, y, sx, sy, ix, iy):
    """Sample positions of pixel (x, y) on every plane into ix, iy (D,) (branch-free, vectorised)."""
    px = A[0, 0] * x + A[0, 1] * y + A[0, 2]
    py = A[1, 0] * x + A[1, 1] * y + A[1, 2]
    pz = A[2, 0] * x + A[2, 1] * y + A[2, 2]
    for d in range(inv_depths.shape[0]):
        inv_w = 1.0 / (pz + b[2] * inv_depths[d] + 1e-8)
        ix[d] = (px + b[0] * inv_depths[d]) * inv_w * sx
        iy[d] = (py + b[1] * inv_depths[d]) * inv_w * sy


@numba.njit(inline="always")
def _bilinear(ix, iy, width, height, wts):
    """The four bilinear corners of (ix, iy): False when no corner is inside the image (``ix ≤ −1``, ``ix ≥ W``, …,
    or NaN), else True, with their weights in wts (NW, NE, SW, SE; 0 for a corner outside the image, i.e. zero
    padding) and clamped, valid corner indices ``(x0, x1, y0, y1)``."""
    if not (ix > -1.0 and ix < width and iy > -1.0 and iy < height):
        return False, 0, 0, 0, 0
    fx, fy = math.floor(ix), math.floor(iy)
    x0, y0 = int(fx), int(fy)
    tx, ty = ix - fx, iy - fy
    wts[0] = (1.0 - tx) * (1.0 - ty) if x0 >= 0 and y0 >= 0 else 0.0
    wts[1] = tx * (1.0 - ty) if x0 + 1 < width and y0 >= 0 else 0.0
    wts[2] = (1.0 - tx) * ty if x0 >= 0 and y0 + 1 < height else 0.0
    wts[3] = tx * ty if x0 + 1 < width and y0 + 1 < height else 0.0
    return True, max(x0, 0), min(x0 + 1, width - 1), max(y0, 0), min(y0 + 1, height - 1)


@numba.njit(parallel=True, fastmath=True, cache=True)
def cost_forward(ref, srcs, A, b, inv_depths, scale_xy, out):
    """ref (B, H, W, C); srcs (M, B, H, W, C); A (M, B, 3, 3), b (M, B, 3) float64; inv_depths (D,) float64
    (1 / plane depth); scale_xy (2,) float64; out (B, H, W, D), overwritten."""
    n_frames, batch, height, width, channels = srcs.shape
    n_planes = inv_depths.shape[0]
    norm = 1.0 / (channels * n_frames)
    sx, sy = scale_xy[0], scale_xy[1]
    for row in numba.prange(batch * height):
        bi = row // height
        y = row % height
        zero = np.zeros(1, ref.dtype)[0]  # accumulate the dot products in the feature dtype
        wts = np.empty(4, ref.dtype)  # bilinear weights in the feature dtype
        ix = np.empty(n_planes)
        iy = np.empty(n_planes)
        for x in range(width):
            r = ref[bi, y, x]
            o = out[bi, y, x]
            for d in range(n_planes):
                o[d] = 0.0
            for m in range(n_frames):
                src = srcs[m, bi]
                _positions(A[m, bi], b[m, bi], inv_depths, x, y, sx, sy, ix, iy)
                for d in range(n_planes):
                    inside, xa, xb, ya, yb = _bilinear(ix[d], iy[d], width, height, wts)
                    if not inside:
                        continue
                    s00, s01, s10, s11 = src[ya, xa], src[ya, xb], src[yb, xa], src[yb, xb]
                    w00, w01, w10, w11 = wts[0], wts[1], wts[2], wts[3]
                    dot = zero
                    for c in range(channels):
                        dot += r[c] * (w00 * s00[c] + w01 * s01[c] + w10 * s10[c] + w11 * s11[c])
                    o[d] += dot
            for d in range(n_planes):
                o[d] *= norm


@numba.njit(parallel=True, fastmath=True, cache=True)
def cost_backward(grad, ref, srcs, A, b, inv_depths, scale_xy, grad_ref, grad_src_chunks):
    """grad (B, H, W, D); writes grad_ref (B, H, W, C) and grad_src_chunks (N_CHUNKS, M, B, H, W, C) (each chunk
    zeroes its own buffer); the source gradient is ``grad_src_chunks.sum(0)``."""
    n_frames, batch, height, width, channels = srcs.shape
    n_planes = inv_depths.shape[0]
    norm = 1.0 / (channels * n_frames)
    sx, sy = scale_xy[0], scale_xy[1]
    n_rows = batch * height
    n_chunks = grad_src_chunks.shape[0]
    for chunk in numba.prange(n_chunks):
        grad_src_chunks[chunk] = 0.0
        cast = np.empty(1, ref.dtype)  # tap weights in the feature dtype
        wts = np.empty(4)
        ix = np.empty(n_planes)
        iy = np.empty(n_planes)
        for row in range(chunk * n_rows // n_chunks, (chunk + 1) * n_rows // n_chunks):
            bi = row // height
            y = row % height
            for x in range(width):
                r = ref[bi, y, x]
                gr = grad_ref[bi, y, x]
                for c in range(channels):
                    gr[c] = 0.0
                for m in range(n_frames):
                    src = srcs[m, bi]
                    gsrc = grad_src_chunks[chunk, m, bi]
                    _positions(A[m, bi], b[m, bi], inv_depths, x, y, sx, sy, ix, iy)
                    for d in range(n_planes):
                        g = grad[bi, y, x, d] * norm
                        if g == 0.0:
                            continue
                        inside, xa, xb, ya, yb = _bilinear(ix[d], iy[d], width, height, wts)
                        if not inside:
                            continue
                        for k in range(4):
                            if wts[k] == 0.0:
                                continue
                            xk = xb if k & 1 else xa
                            yk = yb if k >> 1 else ya
                            cast[0] = g * wts[k]
                            gw = cast[0]
                            s = src[yk, xk]
                            gs = gsrc[yk, xk]
                            for c in range(channels):  # two simple loops vectorise where one does not
                                gr[c] += gw * s[c]
                            for c in range(channels):
                                gs[c] += gw * r[c]


def set_threads(n: int) -> None:
    """Use ``n`` threads in the kernels (capped at numba's pool size)."""
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
