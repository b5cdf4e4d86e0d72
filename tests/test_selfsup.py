"""Self-supervised losses (videomvs.train.selfsup): hand-worked cases, a synthetic scene, gradchecks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from videomvs.train.selfsup import (
    SelfSupWeights,
    denormalize_image,
    depth_consistency,
    edge_aware_smoothness,
    identity_error,
    photometric_error,
    photometric_loss,
    reproject_source,
    selfsup_loss,
    ssim_dissimilarity,
)


def _K(width: int, height: int, dtype=torch.float32) -> torch.Tensor:
    f = 0.8 * width
    return torch.tensor([[[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]]], dtype=dtype)


def _shift(x: float, dtype=torch.float32) -> torch.Tensor:
    T = torch.eye(4, dtype=dtype)[None].clone()
    T[0, 0, 3] = x
    return T


def test_identical_images_give_zero_error_and_loss():
    torch.manual_seed(0)
    image = torch.rand(1, 3, 16, 20)
    assert torch.equal(ssim_dissimilarity(image, image), torch.zeros_like(image))
    assert float(photometric_error(image, image).abs().max()) == 0.0
    depth = torch.full((1, 1, 16, 20), 2.0)
    # a source identical to the reference seen from the same pose: the warp is the identity
    loss, mask = photometric_loss(image, [image, image], depth, [_shift(0.0), _shift(0.0)], _K(20, 16),
                                  automask=False)
    assert float(loss) < 1e-6 and bool(mask.all())
    total, terms = selfsup_loss(image, [image], [torch.full((1, 1, 16, 20), 0.5)], [_shift(0.0)], _K(20, 16),
                                SelfSupWeights(automask=False))
    assert float(total) < 1e-6 and float(terms["smoothness"]) == 0.0  # constant inverse depth is smooth


def test_automask_drops_pixels_that_do_not_move():
    torch.manual_seed(0)
    image = torch.rand(1, 3, 12, 14)
    depth = torch.full((1, 1, 12, 14), 1.0)
    # the camera moved but the image did not (static camera content): the unwarped source explains it better
    _, mask = photometric_loss(image, [image], depth, [_shift(0.2)], _K(14, 12))
    assert not bool(mask.any())
    assert float(identity_error(image, [image]).abs().max()) == 0.0


def test_reprojection_validity_mask_marks_pixels_leaving_the_source():
    image = torch.rand(1, 3, 10, 12)
    depth = torch.full((1, 1, 10, 12), 1.0)
    _, valid = reproject_source(image, depth, _shift(-0.3), _K(12, 10))  # source shifted right: left pixels leave
    assert valid[..., :, -1].all() and not valid[..., :, 0].any()


@pytest.fixture(scope="module")
def synthetic_pair(tmp_path_factory):
    """Two frames of a rendered synthetic scene with ground-truth depth: (ref_rgb, src_rgb, depth, src_T_ref, K)."""
    from videomvs.data.scene import load_scene
    from videomvs.synthetic import SyntheticConfig, write_scene

    root = write_scene(SyntheticConfig(seed=3, n_frames=12, width=128, height=96, texture_size=64, min_speed=1.0,
                                       max_speed=1.5), tmp_path_factory.mktemp("selfsup") / "scene", progress=False)
    scene = load_scene(root)
    ref, src = 6, 9
    to_t = lambda a: torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
    rgb = lambda i: to_t(scene.image(i)).permute(2, 0, 1)[None].float() / 255.0  # noqa: E731
    depth = to_t(scene.depth(ref))[None, None].float()
    depth = torch.where(depth > 0, depth, torch.full_like(depth, float(depth[depth > 0].median())))
    src_T_ref = to_t(np.linalg.inv(scene.world_T_cam[src]) @ scene.world_T_cam[ref])[None].float()
    return rgb(ref), rgb(src), depth, src_T_ref, to_t(scene.K)[None].float()


def test_correct_depth_beats_a_30_percent_wrong_one(synthetic_pair):
    ref, src, depth, src_T_ref, K = synthetic_pair
    assert float(src_T_ref[0, :3, 3].norm()) > 0.05  # the frames are far enough apart to see depth
    right, _ = photometric_loss(ref, [src], depth, [src_T_ref], K)
    for wrong_depth in (1.3 * depth, depth / 1.3):
        wrong, _ = photometric_loss(ref, [src], wrong_depth, [src_T_ref], K)
        assert float(right) < 0.8 * float(wrong)


def test_gradcheck_float64():
    torch.manual_seed(0)
    h, w = 6, 7
    ref = torch.rand(1, 3, h, w, dtype=torch.float64)
    src = torch.rand(1, 3, h, w, dtype=torch.float64)
    K = _K(w, h, torch.float64)
    depth = (1.5 + 0.3 * torch.rand(1, 1, h, w, dtype=torch.float64)).requires_grad_()
    pose = _shift(0.05, torch.float64)
    photometric = lambda d: photometric_loss(ref, [src], d, [pose], K, automask=False)[0]  # noqa: E731
    assert torch.autograd.gradcheck(photometric, (depth,), eps=1e-6, atol=1e-5)
    inverse = (0.5 + torch.rand(1, 1, h, w, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda d: edge_aware_smoothness(d, ref), (inverse,), eps=1e-6, atol=1e-6)
    other = (1.5 + 0.3 * torch.rand(1, 1, h, w, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: depth_consistency(a, b, pose, K), (depth, other), eps=1e-6,
                                    atol=1e-5)


def test_consistency_is_zero_for_a_consistent_plane():
    K = _K(16, 12)
    depth = torch.full((1, 1, 12, 16), 2.0)
    # a fronto-parallel plane at 2 m seen from a camera moved 0.1 m sideways is still at 2 m
    assert float(depth_consistency(depth, depth, _shift(0.1), K)) < 1e-6
    assert float(depth_consistency(depth, 1.2 * depth, _shift(0.1), K)) > 0.05


def test_denormalize_inverts_the_network_normalisation():
    from videomvs.data.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB

    rgb = torch.rand(1, 3, 4, 5)
    mean = torch.tensor(IMAGENET_MEAN_RGB).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD_RGB).view(1, 3, 1, 1)
    assert torch.allclose(denormalize_image((rgb - mean) / std), rgb, atol=1e-6)


def test_shapes_are_checked():
    image = torch.rand(1, 3, 8, 8)
    with pytest.raises(ValueError, match="depth_ref_b1hw"):
        photometric_loss(image, [image], torch.ones(1, 8, 8), [_shift(0.0)], _K(8, 8))
    with pytest.raises(ValueError, match="M >= 1"):
        photometric_loss(image, [], torch.ones(1, 1, 8, 8), [], _K(8, 8))
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        photometric_error(image[:, :1], image[:, :1])
    with pytest.raises(ValueError, match="scales"):
        SelfSupWeights(scales=0)
