"""Preprocessing against the official fixture and hand-worked crops, resizes and intrinsics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from videomvs.data.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB, Preprocessor, image_to_tensor
from videomvs.data.scene import load_scene
from videomvs.errors import ConfigError


@pytest.fixture(scope="module")
def pairnet_fixture(shared_dir):
    with np.load(shared_dir / "conformance" / "pairnet_hololens.npz") as data:
        return {k: data[k] for k in ("K_full", "image_0", "keyframe_index")}


@pytest.fixture(scope="module")
def hololens(hololens_dir):
    return load_scene(hololens_dir, check_files=False)


def test_K_full_is_bit_identical_to_the_official(hololens, pairnet_fixture):
    pre = Preprocessor(hololens.K, hololens.image_size)
    assert pre.K_33.dtype == np.float32
    assert np.array_equal(pre.K_33, pairnet_fixture["K_full"])
    assert (pre.crop_x, pre.crop_y) == (0, 0)
    # the naive float64 computation rounded at the end is one ulp off in cx: the float32 order matters
    naive = np.float32(hololens.K[0, 2] * 320 / 540)
    assert naive != pairnet_fixture["K_full"][0, 2]


def test_K_scaled_halves_and_32nds(hololens, pairnet_fixture):
    pre = Preprocessor(hololens.K, hololens.image_size)
    half = pre.K_scaled(2)
    assert half.dtype == np.float32
    assert np.array_equal(half[:2], pairnet_fixture["K_full"][:2] / np.float32(2))
    assert np.array_equal(half[2], [0, 0, 1])
    np.testing.assert_allclose(pre.K_scaled(32)[0, 0], 293.66977 / 32, rtol=1e-6)


def test_reference_image_matches_the_official(hololens, pairnet_fixture):
    pre = Preprocessor(hololens.K, hololens.image_size)
    i = int(pairnet_fixture["keyframe_index"][0])
    assert hololens.names[i] == "00009.png"
    image = pre.image(hololens.image(i))
    assert image.shape == (256, 320, 3) and image.dtype == np.float32
    expected = pairnet_fixture["image_0"]  # (3, 256, 320)
    assert np.abs(image.transpose(2, 0, 1) - expected).max() <= 1e-5
    tensor = image_to_tensor(image)
    assert tensor.shape == (1, 3, 256, 320) and tensor.dtype == torch.float32
    assert np.abs(tensor[0].numpy() - expected).max() <= 1e-5


def test_constant_image_normalisation_by_hand():
    pre = Preprocessor(np.diag([10.0, 10.0, 1.0]), (8, 6), (4, 3))
    rgb = np.empty((6, 8, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 51, 102, 204  # 0.2, 0.4, 0.8 of 255
    out = pre.image(rgb)
    assert out.shape == (3, 4, 3)
    for c, v in enumerate((51, 102, 204)):
        expected = (np.float32(v) / np.float32(255) - np.float32(IMAGENET_MEAN_RGB[c])) / np.float32(IMAGENET_STD_RGB[c])
        assert np.all(out[..., c] == expected)


def test_resize_happens_on_float32_not_uint8():
    # width 2 -> 1 samples halfway: 127.5 in float32 (uint8 resizing would round to 128)
    pre = Preprocessor(np.diag([1.0, 1.0, 1.0]), (2, 1), (1, 1))
    rgb = np.zeros((1, 2, 3), np.uint8)
    rgb[0, 1] = 255
    out = pre.image(rgb)
    for c in range(3):
        expected = (np.float32(0.5) - np.float32(IMAGENET_MEAN_RGB[c])) / np.float32(IMAGENET_STD_RGB[c])
        assert out[0, 0, c] == expected


def test_horizontal_crop_by_hand():
    K = np.array([[495.5, 0.0, 269.5], [0.0, 495.4, 169.2], [0.0, 0.0, 1.0]])
    pre = Preprocessor(K, (540, 360), crop=True)
    # aspect 1.5 > 1.25: keep 360·1.25 = 450 columns, crop floor(90 / 2) = 45 on each side
    assert (pre.crop_x, pre.crop_y) == (45, 0)
    expected = [495.5 * 320 / 450, 495.4 * 256 / 360, (269.5 - 45) * 320 / 450, 169.2 * 256 / 360]
    np.testing.assert_allclose(pre.K_33[[0, 1, 0, 1], [0, 1, 2, 2]], expected, rtol=1e-6)


def test_vertical_crop_and_distortion_crop_by_hand():
    pre = Preprocessor(np.diag([100.0, 100.0, 1.0]), (320, 320), crop=True)
    assert (pre.crop_x, pre.crop_y) == (0, 32)  # 320 / 1.25 = 256 rows kept
    # 540×360 with 10 px distortion crop: 520×340 -> 425 columns kept, crop 47 + 10 left/right, 10 top/bottom
    K = np.array([[500.0, 0.0, 270.0], [0.0, 500.0, 180.0], [0.0, 0.0, 1.0]])
    pre = Preprocessor(K, (540, 360), crop=True, distortion_crop=10)
    assert (pre.crop_x, pre.crop_y) == (57, 10)
    expected = [500 * 320 / 426, 500 * 256 / 340, (270 - 57) * 320 / 426, (180 - 10) * 256 / 340]
    np.testing.assert_allclose(pre.K_33[[0, 1, 0, 1], [0, 1, 2, 2]], expected, rtol=1e-6)


def test_crop_removes_the_right_pixels():
    # 8×4 -> 4×4 with crop: columns 2..5 survive and the resize is the identity
    pre = Preprocessor(np.diag([1.0, 1.0, 1.0]), (8, 4), (4, 4), crop=True)
    assert (pre.crop_x, pre.crop_y) == (2, 0)
    rgb = np.repeat(np.repeat(np.arange(8, dtype=np.uint8)[None, :, None] * 10, 4, axis=0), 3, axis=2)
    out = pre.image(rgb)
    raw = out[..., 0] * np.float32(IMAGENET_STD_RGB[0]) + np.float32(IMAGENET_MEAN_RGB[0])
    np.testing.assert_allclose(raw[0] * 255, [20, 30, 40, 50], atol=1e-3)
    depth = np.tile(np.arange(8, dtype=np.float32), (4, 1))
    np.testing.assert_array_equal(pre.depth(depth)[0], [2, 3, 4, 5])


def test_depth_nearest_resize():
    pre = Preprocessor(np.diag([1.0, 1.0, 1.0]), (4, 4), (2, 2))
    depth = np.arange(16, dtype=np.float32).reshape(4, 4)
    out = pre.depth(depth)
    np.testing.assert_array_equal(out, [[0, 2], [8, 10]])  # nearest: source pixels (0,0), (0,2), (2,0), (2,2)
    assert out.dtype == np.float32


def test_bad_inputs():
    pre = Preprocessor(np.eye(3), (8, 6), (4, 4))
    with pytest.raises(ValueError, match="shape"):
        pre.image(np.zeros((6, 7, 3), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        pre.depth(np.zeros((6, 8, 1), np.float32))
    with pytest.raises(ValueError):
        Preprocessor(np.eye(4), (8, 6))
    with pytest.raises(ConfigError, match="crop=True"):
        Preprocessor(np.eye(3), (8, 6), distortion_crop=2)
    with pytest.raises(ValueError):
        image_to_tensor(np.zeros((4, 4), np.float32))
