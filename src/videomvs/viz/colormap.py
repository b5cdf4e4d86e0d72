"""Colour-mapped depth and error pictures, colour bars and ``input | prediction | ground truth | error`` strips.

All images are NumPy H×W×3 uint8 **RGB**. Colour maps come from matplotlib's registry (no GUI backend is
touched: only ``matplotlib.colormaps`` is used). Values are mapped linearly from ``[vmin, vmax]`` and clipped;
invalid pixels (0, negative or non-finite depth; non-finite error) get a fixed colour: black for depth,
mid grey for error maps (so they differ from the black "zero error" end of the default ``magma`` map).
"""

from __future__ import annotations

import functools

import numpy as np

from videomvs.errors import MissingDependencyError

DEPTH_INVALID_RGB = (0, 0, 0)
ERROR_INVALID_RGB = (110, 110, 110)
BLANK_RGB = (40, 40, 40)
TEXT_BG_RGB = (255, 255, 255)
TEXT_RGB = (0, 0, 0)


@functools.lru_cache(maxsize=16)
def colormap_lut(name: str) -> np.ndarray:
    """256×3 uint8 lookup table of a matplotlib colour map (e.g. "turbo", "magma", "viridis").

    Raises:
        MissingDependencyError: matplotlib is not installed.
        ValueError: unknown colour map name.
    """
    try:
        import matplotlib
    except ImportError as exc:
        raise MissingDependencyError(
            'colour maps need matplotlib: pip install "videomvs[viz]"') from exc
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError as exc:
        raise ValueError(f"unknown colour map {name!r} (try 'turbo', 'magma', 'viridis', 'plasma')") from exc
    lut = cmap(np.linspace(0.0, 1.0, 256))[:, :3]
    lut = np.round(lut * 255.0).astype(np.uint8)
    lut.setflags(write=False)
    return lut


def colorize(values_hw: np.ndarray, vmin: float, vmax: float, cmap: str, valid_hw: np.ndarray | None = None,
             invalid_rgb: tuple[int, int, int] = DEPTH_INVALID_RGB) -> np.ndarray:
    """Map an H×W array linearly from ``[vmin, vmax]`` (clipped) through a colour map.

    Args:
        values_hw: H×W values.
        vmin, vmax: value range of the colour map's two ends (``vmax > vmin``).
        cmap: matplotlib colour-map name.
        valid_hw: H×W bool mask; pixels outside it (and non-finite values) get ``invalid_rgb``.
        invalid_rgb: colour of invalid pixels.

    Returns:
        H×W×3 uint8 RGB.
    """
    values = np.asarray(values_hw, dtype=np.float64)
    if values.ndim != 2:
        raise ValueError(f"expected an H×W array, got shape {values.shape}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"need finite vmin < vmax, got vmin={vmin}, vmax={vmax}")
    valid = np.isfinite(values)
    if valid_hw is not None:
        valid &= np.asarray(valid_hw, dtype=bool)
    scaled = np.clip((np.where(valid, values, vmin) - vmin) / (vmax - vmin), 0.0, 1.0)
    index = np.round(scaled * 255.0).astype(np.int64)
    out = colormap_lut(cmap)[index]
    out[~valid] = invalid_rgb
    return out


def colorize_depth(depth_hw: np.ndarray, vmin: float, vmax: float, cmap: str = "turbo") -> np.ndarray:
    """Colour-mapped depth (metres); depth ≤ 0 or non-finite is black. Returns H×W×3 uint8 RGB."""
    depth = np.asarray(depth_hw, dtype=np.float64)
    return colorize(depth, vmin, vmax, cmap, valid_hw=np.isfinite(depth) & (depth > 0))


def colorize_error(abs_err_hw: np.ndarray, vmax: float, cmap: str = "magma") -> np.ndarray:
    """Colour-mapped absolute error in ``[0, vmax]`` metres; NaN marks "no error defined" (grey).

    Returns:
        H×W×3 uint8 RGB.
    """
    return colorize(abs_err_hw, 0.0, vmax, cmap, invalid_rgb=ERROR_INVALID_RGB)


def _font_scale(width: int) -> float:
    return float(np.clip(width / 700.0, 0.3, 0.8))


def _put_text(image: np.ndarray, text: str, org_xy: tuple[int, int], scale: float,
              color: tuple[int, int, int] = TEXT_RGB, align: str = "left") -> None:
    import cv2

    (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = org_xy
    if align == "center":
        x -= tw // 2
    elif align == "right":
        x -= tw
    x = int(np.clip(x, 1, max(1, image.shape[1] - tw - 1)))
    cv2.putText(image, text, (x, int(y)), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _format_value(value: float) -> str:
    return f"{value:.2f}".rstrip("0").rstrip(".") if abs(value) < 100 else f"{value:.0f}"


def colorbar_height(width: int) -> int:
    """Height in pixels of the bar that :func:`add_colorbar` appends to an image of this width."""
    return int(round(34 * _font_scale(width) / 0.5))


def add_colorbar(image: np.ndarray, vmin: float, vmax: float, label: str, cmap: str = "turbo") -> np.ndarray:
    """Append a horizontal colour bar under an image, with the values of its two ends and a label in the middle.

    Args:
        image: H×W×3 uint8 RGB.
        vmin, vmax: values at the bar's left and right ends.
        label: unit or quantity, e.g. "depth [m]".
        cmap: colour-map name (the same one the image was coloured with).

    Returns:
        (H + colorbar_height(W))×W×3 uint8 RGB.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"expected an H×W×3 uint8 image, got shape {image.shape} dtype {image.dtype}")
    h, w = image.shape[:2]
    bar_h = colorbar_height(w)
    scale = _font_scale(w)
    panel = np.empty((bar_h, w, 3), dtype=np.uint8)
    panel[:] = TEXT_BG_RGB
    margin = max(4, w // 40)
    ramp_h = max(4, bar_h // 3)
    xs = np.linspace(0.0, 1.0, max(1, w - 2 * margin))
    ramp = colormap_lut(cmap)[np.round(xs * 255).astype(np.int64)]
    panel[2:2 + ramp_h, margin:w - margin] = ramp[None, :, :]
    text_y = bar_h - max(3, bar_h // 8)
    _put_text(panel, _format_value(vmin), (margin, text_y), scale)
    _put_text(panel, label, (w // 2, text_y), scale, align="center")
    _put_text(panel, _format_value(vmax), (w - margin, text_y), scale, align="right")
    return np.concatenate([image, panel], axis=0)


def add_title(image: np.ndarray, title: str) -> np.ndarray:
    """Prepend a white band with a centred title. Returns (H + band)×W×3 uint8."""
    h, w = image.shape[:2]
    scale = _font_scale(w)
    band_h = int(round(24 * scale / 0.5))
    band = np.empty((band_h, w, 3), dtype=np.uint8)
    band[:] = TEXT_BG_RGB
    _put_text(band, title, (w // 2, band_h - max(3, band_h // 4)), scale, align="center")
    return np.concatenate([band, np.asarray(image, dtype=np.uint8)], axis=0)


def _blank_panel(size_wh: tuple[int, int], text: str) -> np.ndarray:
    w, h = size_wh
    panel = np.empty((h, w, 3), dtype=np.uint8)
    panel[:] = BLANK_RGB
    _put_text(panel, text, (w // 2, h // 2), _font_scale(w), color=(200, 200, 200), align="center")
    return panel


def _resize(array: np.ndarray, size_wh: tuple[int, int], nearest: bool) -> np.ndarray:
    import cv2

    if array.shape[1] == size_wh[0] and array.shape[0] == size_wh[1]:
        return array
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(array, (int(size_wh[0]), int(size_wh[1])), interpolation=interp)


def abs_depth_error(pred_hw: np.ndarray, gt_hw: np.ndarray) -> np.ndarray:
    """|pred − gt| where both are valid (> 0 and finite), NaN elsewhere; GT is resized to the prediction's size
    with nearest-neighbour sampling first (no new depth values are invented). Returns H×W float32."""
    pred = np.asarray(pred_hw, dtype=np.float32)
    gt = _resize(np.asarray(gt_hw, dtype=np.float32), (pred.shape[1], pred.shape[0]), nearest=True)
    valid = np.isfinite(pred) & (pred > 0) & np.isfinite(gt) & (gt > 0)
    return np.where(valid, np.abs(pred - gt), np.nan).astype(np.float32)


def strip_image(
    image_rgb: np.ndarray,
    pred_depth_hw: np.ndarray,
    gt_depth_hw: np.ndarray | None = None,
    depth_range: tuple[float, float] = (0.0, 5.0),
    error_max: float = 0.5,
    depth_cmap: str = "turbo",
    error_cmap: str = "magma",
    title: str | None = None,
) -> np.ndarray:
    """One strip ``input | prediction | ground truth | |error|``, each panel titled, with colour bars.

    All panels have the prediction's resolution (the input is area-resized, the GT nearest-resized). Depth
    panels share the fixed ``depth_range``; the error panel maps ``[0, error_max]`` metres. Without GT the
    last two panels are blank and say so.

    Args:
        image_rgb: H'×W'×3 uint8 RGB input image.
        pred_depth_hw: H×W predicted depth (metres).
        gt_depth_hw: ground-truth depth (metres, any resolution) or ``None``.
        depth_range: (min, max) of the depth colour maps, metres.
        error_max: upper end of the error colour map, metres.
        depth_cmap, error_cmap: colour-map names.
        title: text written on the input panel's bar (e.g. the frame name).

    Returns:
        H_s×(4·W + 6)×3 uint8 RGB (2-pixel white gaps between the panels).
    """
    pred = np.asarray(pred_depth_hw, dtype=np.float32)
    if pred.ndim != 2:
        raise ValueError(f"pred_depth_hw must be H×W, got shape {pred.shape}")
    image_rgb = np.asarray(image_rgb)
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"image_rgb must be H×W×3 uint8, got shape {image_rgb.shape} dtype {image_rgb.dtype}")
    h, w = pred.shape
    vmin, vmax = depth_range
    depth_label, error_label = "depth [m]", "|error| [m]"

    inp = _resize(image_rgb, (w, h), nearest=False)
    inp_panel = np.concatenate([inp, np.full((colorbar_height(w), w, 3), TEXT_BG_RGB, dtype=np.uint8)], axis=0)
    if title:
        _put_text(inp_panel, title, (w // 2, h + colorbar_height(w) // 2 + 4), _font_scale(w), align="center")
    pred_panel = add_colorbar(colorize_depth(pred, vmin, vmax, depth_cmap), vmin, vmax, depth_label, depth_cmap)
    if gt_depth_hw is not None:
        gt = _resize(np.asarray(gt_depth_hw, dtype=np.float32), (w, h), nearest=True)
        gt_panel = add_colorbar(colorize_depth(gt, vmin, vmax, depth_cmap), vmin, vmax, depth_label, depth_cmap)
        err = abs_depth_error(pred, gt)
        err_panel = add_colorbar(colorize_error(err, error_max, error_cmap), 0.0, error_max, error_label,
                                 error_cmap)
    else:
        gt_panel = add_colorbar(_blank_panel((w, h), "no ground truth"), vmin, vmax, depth_label, depth_cmap)
        err_panel = add_colorbar(_blank_panel((w, h), "no ground truth"), 0.0, error_max, error_label,
                                 error_cmap)
    panels = [add_title(p, t) for p, t in zip(
        (inp_panel, pred_panel, gt_panel, err_panel), ("input", "prediction", "ground truth", "|error|"))]
    gap = np.full((panels[0].shape[0], 2, 3), TEXT_BG_RGB, dtype=np.uint8)
    row: list[np.ndarray] = []
    for i, p in enumerate(panels):
        if i:
            row.append(gap)
        row.append(p)
    return np.concatenate(row, axis=1)
