"""Image, depth and intrinsics preprocessing exactly as the official DeepVideoMVS test scripts do it.

The official ``PreprocessImage`` (``dvmvs/dataset_loader.py``) optionally centre-crops the image to the target
aspect ratio, resizes it with bilinear interpolation **on the float32 image**, divides by 255 and normalises each
channel with the ImageNet mean and std, all in float32. The intrinsics are scaled without a half-pixel
correction (``docs/conventions.md``) in float32 arithmetic, so :attr:`Preprocessor.K_33` is bit-identical to the
official ``K_full``.
"""

from __future__ import annotations

import math

import numpy as np

from videomvs.errors import ConfigError

IMAGENET_MEAN_RGB: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB: tuple[float, float, float] = (0.229, 0.224, 0.225)
RGB_SCALE = 255.0

DEFAULT_SIZE: tuple[int, int] = (320, 256)
"""(width, height) of the official test resolution."""


class Preprocessor:
    """Crop/resize/normalise frames of one camera to the network resolution, as the official test scripts.

    Args:
        K_33: ``(3, 3)`` intrinsics at ``old_size`` (rounded to float32 first, as the official scripts load it).
        old_size: ``(width, height)`` of the input images.
        new_size: ``(width, height)`` of the network input, ``(320, 256)`` by default.
        crop: centre-crop to the aspect ratio of ``new_size`` before resizing (the official ``perform_crop``,
            off in the official test configuration).
        distortion_crop: pixels removed on every side before the aspect crop (the official
            ``distortion_crop``); only meaningful with ``crop=True``.

    Attributes:
        K_33: ``(3, 3)`` float32 intrinsics at ``new_size``.
        crop_x, crop_y: pixels removed from the left and right (top and bottom) before resizing.
        old_size, new_size: as given.

    Raises:
        ConfigError: for non-positive sizes, a negative ``distortion_crop``, ``distortion_crop`` without ``crop``,
            or a crop that leaves no pixels.
        ValueError: if ``K_33`` is not a 3×3 matrix.
    """

    def __init__(
        self,
        K_33: np.ndarray,
        old_size: tuple[int, int],
        new_size: tuple[int, int] = DEFAULT_SIZE,
        *,
        crop: bool = False,
        distortion_crop: int = 0,
    ) -> None:
        K_33 = np.asarray(K_33)
        if K_33.shape != (3, 3):
            raise ValueError(f"K_33 must be a 3×3 matrix, got shape {K_33.shape}")
        old_w, old_h = (int(v) for v in old_size)
        new_w, new_h = (int(v) for v in new_size)
        if min(old_w, old_h, new_w, new_h) < 1:
            raise ConfigError(f"image sizes must be positive, got old {old_size} and new {new_size}")
        if distortion_crop < 0:
            raise ConfigError(f"distortion_crop must be >= 0, got {distortion_crop}")
        if distortion_crop and not crop:
            raise ConfigError("distortion_crop needs crop=True (the official code ignores it without perform_crop)")
        self.old_size = (old_w, old_h)
        self.new_size = (new_w, new_h)
        self.crop = bool(crop)
        self.distortion_crop = int(distortion_crop)

        K32 = K_33.astype(np.float32)
        fx, fy, cx, cy = K32[0, 0], K32[1, 1], K32[0, 2], K32[1, 2]
        if crop:
            inner_w = old_w - 2 * distortion_crop
            inner_h = old_h - 2 * distortion_crop
            if inner_w < 1 or inner_h < 1:
                raise ConfigError(f"distortion_crop {distortion_crop} leaves no pixels of a {old_w}×{old_h} image")
            old_aspect = float(inner_w) / float(inner_h)
            new_aspect = float(new_w) / float(new_h)
            if old_aspect > new_aspect:  # too wide: crop left and right
                target_w = inner_h * new_aspect
                self.crop_x = int(math.floor((inner_w - target_w) / 2.0)) + distortion_crop
                self.crop_y = distortion_crop
            else:  # too tall: crop top and bottom
                target_h = inner_w / new_aspect
                self.crop_x = distortion_crop
                self.crop_y = int(math.floor((inner_h - target_h) / 2.0)) + distortion_crop
            cx = cx - np.float32(self.crop_x)
            cy = cy - np.float32(self.crop_y)
        else:
            self.crop_x = 0
            self.crop_y = 0
        mid_w = old_w - 2 * self.crop_x
        mid_h = old_h - 2 * self.crop_y
        if mid_w < 1 or mid_h < 1:
            raise ConfigError(f"the crop leaves no pixels of a {old_w}×{old_h} image")
        # float32 arithmetic, as numpy >= 2 (NEP 50) does for float32 scalar * Python float in the official code
        factor_x = np.float32(float(new_w) / float(mid_w))
        factor_y = np.float32(float(new_h) / float(mid_h))
        K_new = np.zeros((3, 3), dtype=np.float32)
        K_new[0, 0] = np.float32(fx) * factor_x
        K_new[1, 1] = np.float32(fy) * factor_y
        K_new[0, 2] = np.float32(cx) * factor_x
        K_new[1, 2] = np.float32(cy) * factor_y
        K_new[2, 2] = 1.0
        self.K_33: np.ndarray = K_new

    def _check_input(self, array: np.ndarray, what: str, ndim: int) -> None:
        old_w, old_h = self.old_size
        if array.ndim != ndim or array.shape[:2] != (old_h, old_w) or (ndim == 3 and array.shape[2] != 3):
            expected = f"({old_h}, {old_w}, 3)" if ndim == 3 else f"({old_h}, {old_w})"
            raise ValueError(f"{what} must have shape {expected} for this Preprocessor, got {array.shape}")

    def _crop(self, array: np.ndarray) -> np.ndarray:
        h, w = array.shape[:2]
        return array[self.crop_y : h - self.crop_y, self.crop_x : w - self.crop_x]

    def image(self, image_rgb_u8: np.ndarray) -> np.ndarray:
        """Preprocess one RGB image for the networks.

        Args:
            image_rgb_u8: ``(H, W, 3)`` uint8 RGB at ``old_size`` (float input in 0..255 is accepted too).

        Returns:
            ``(H', W', 3)`` float32 at ``new_size``: cropped, bilinearly resized (on float32), divided by 255,
            then ``(x − mean) / std`` per channel (ImageNet statistics), in the official order of operations.
        """
        image_rgb_u8 = np.asarray(image_rgb_u8)
        self._check_input(image_rgb_u8, "image_rgb_u8", 3)
        import cv2

        image = self._crop(image_rgb_u8.astype(np.float32))
        image = cv2.resize(image, self.new_size, interpolation=cv2.INTER_LINEAR)
        image = image / np.float32(RGB_SCALE)
        for c in range(3):
            image[:, :, c] = (image[:, :, c] - np.float32(IMAGENET_MEAN_RGB[c])) / np.float32(IMAGENET_STD_RGB[c])
        return image

    def depth(self, depth_m: np.ndarray) -> np.ndarray:
        """Crop and nearest-resize a depth map to ``new_size``, as the official ``apply_depth``.

        Args:
            depth_m: ``(H, W)`` depth in metres at ``old_size``.

        Returns:
            ``(H', W')`` depth (same dtype; float64 input stays float64) at ``new_size``.
        """
        depth_m = np.asarray(depth_m)
        self._check_input(depth_m, "depth_m", 2)
        import cv2

        return cv2.resize(np.ascontiguousarray(self._crop(depth_m)), self.new_size, interpolation=cv2.INTER_NEAREST)

    def K_scaled(self, divisor: float) -> np.ndarray:
        """``K_33`` with its first two rows divided by ``divisor`` (e.g. 2 for the cost volume, 32 for the LSTM).

        Returns:
            ``(3, 3)`` float32.
        """
        K = self.K_33.copy()
        K[0:2, :] = K[0:2, :] / np.float32(divisor)
        return K


def image_to_tensor(image_hw3: np.ndarray):  # -> torch.Tensor
    """HWC image to a ``1×3×H×W`` float32 torch tensor.

    Args:
        image_hw3: ``(H, W, 3)`` array (e.g. the output of :meth:`Preprocessor.image`).

    Returns:
        ``(1, 3, H, W)`` float32 ``torch.Tensor`` (a copy).
    """
    import torch

    image_hw3 = np.asarray(image_hw3)
    if image_hw3.ndim != 3 or image_hw3.shape[2] != 3:
        raise ValueError(f"image_hw3 must have shape (H, W, 3), got {image_hw3.shape}")
    chw = np.ascontiguousarray(np.transpose(image_hw3, (2, 0, 1)), dtype=np.float32)
    return torch.from_numpy(chw).unsqueeze(0)
