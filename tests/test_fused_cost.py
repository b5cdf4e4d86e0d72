"""The fused cost volume equals the grid_sample reference: float64 to rounding, float32 to the reference's own
float32 error, gradients by float64 gradcheck; both grid normalisations; random and real (HoloLens) features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from videomvs import geometry as g
from videomvs.geometry.fused_cost import fused_cost_volume


def _pose(angle: float, t, dtype=torch.float64) -> torch.Tensor:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    T[:3, 3] = t
    return torch.from_numpy(T)[None].to(dtype)


def _case(batch=2, channels=8, height=12, width=16, n_planes=10, frames=2, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    fx = 0.9 * width
    K = torch.tensor([[fx, 0, width / 2 - 0.5], [0, fx, height / 2 - 0.5], [0, 0, 1]], dtype=dtype)
    K = K.expand(batch, 3, 3).clone()
    ref = torch.randn(batch, channels, height, width, generator=gen, dtype=dtype)
    srcs = [torch.randn(batch, channels, height, width, generator=gen, dtype=dtype) for _ in range(frames)]
    world_T_ref = torch.cat([_pose(0.02 * b, (0.01 * b, 0.0, 0.0), dtype) for b in range(batch)])
    world_T_srcs = [torch.cat([_pose(0.05 * (j + 1) + 0.01 * b, (0.1 * (-1) ** j, 0.03, 0.05 * j), dtype)
                               for b in range(batch)]) for j in range(frames)]
    depths = g.depth_planes(n_planes, 0.25, 20.0, dtype=dtype)
    return ref, srcs, world_T_ref, world_T_srcs, K, depths


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| / max |b|."""
    return float((a.double() - b.double()).abs().max() / b.double().abs().max())


@pytest.mark.parametrize("official_grid", [True, False])
def test_float64_equals_reference(official_grid):
    args = _case()
    ref = g.cost_volume(*args, official_grid=official_grid, method="reference")
    fused = g.cost_volume(*args, official_grid=official_grid, method="fused")
    assert fused.shape == ref.shape and fused.dtype == torch.float64
    assert _rel(fused, ref) <= 1e-10
    assert torch.count_nonzero(ref) > 0.9 * ref.numel()  # most samples fall inside the source image


@pytest.mark.parametrize("official_grid", [True, False])
def test_float32_within_1e5_of_exact_and_as_close_as_the_reference(official_grid):
    args64 = _case(batch=1, channels=32, height=64, width=80, n_planes=64, seed=3)
    exact = g.cost_volume(*args64, official_grid=official_grid, method="reference")
    args32 = [a.float() if isinstance(a, torch.Tensor) else [x.float() for x in a] for a in args64]
    fused = g.cost_volume(*args32, official_grid=official_grid, method="fused")
    reference = g.cost_volume(*args32, official_grid=official_grid, method="reference")
    assert fused.dtype == torch.float32
    assert _rel(fused, exact) <= 1e-5
    # the reference path's own float32 error (its sample positions are float32) bounds the difference
    assert _rel(fused, exact) <= _rel(reference, exact)
    assert _rel(fused, reference) <= 2 * _rel(reference, exact) + 1e-6


@pytest.mark.parametrize("official_grid", [True, False])
def test_gradcheck_float64(official_grid):
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=1, channels=3, height=5, width=6, n_planes=3)
    ref.requires_grad_()
    for s in srcs:
        s.requires_grad_()

    def f(r, s0, s1):
        return fused_cost_volume(r, [s0, s1], world_T_ref, world_T_srcs, K, depths, official_grid=official_grid)

    assert torch.autograd.gradcheck(f, (ref, *srcs), eps=1e-6, atol=1e-8)


def test_gradients_equal_reference_gradients():
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=2, channels=6, height=10, width=14, n_planes=8)
    grad_out = torch.randn(2, 8, 10, 14, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = []
    for method in ("reference", "fused"):
        leaves = [ref.clone().requires_grad_()] + [s.clone().requires_grad_() for s in srcs]
        cost = g.cost_volume(leaves[0], leaves[1:], world_T_ref, world_T_srcs, K, depths, method=method)
        grads.append(torch.autograd.grad((cost * grad_out).sum(), leaves))
    for a, b in zip(*grads):
        assert _rel(b, a) <= 1e-10


def test_deterministic_backward_for_any_thread_count():
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=2, channels=16, height=16, width=20, n_planes=16,
                                                          dtype=torch.float32)
    previous = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2, 1):
            torch.set_num_threads(threads)
            leaves = [ref.clone().requires_grad_()] + [s.clone().requires_grad_() for s in srcs]
            cost = fused_cost_volume(leaves[0], leaves[1:], world_T_ref, world_T_srcs, K, depths)
            results.append(torch.autograd.grad(cost.square().sum(), leaves))
    finally:
        torch.set_num_threads(previous)
    for run in results[1:]:
        for a, b in zip(results[0], run):
            assert torch.equal(a, b)


def test_bfloat16_features_and_channels_last():
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(dtype=torch.float32)
    ref16 = ref.bfloat16().contiguous(memory_format=torch.channels_last)
    srcs16 = [s.bfloat16() for s in srcs]
    cost16 = fused_cost_volume(ref16, srcs16, world_T_ref, world_T_srcs, K, depths)
    assert cost16.dtype == torch.bfloat16
    assert cost16.is_contiguous(memory_format=torch.channels_last)
    widened = g.cost_volume(ref16.float(), [s.float() for s in srcs16], world_T_ref, world_T_srcs, K, depths,
                            method="reference")
    assert _rel(cost16, widened) <= 1e-2  # bfloat16 rounding of the output only


def test_points_behind_the_camera_and_outside_match_reference():
    ref, srcs, world_T_ref, _, K, depths = _case(batch=1, frames=2)
    behind = _pose(np.pi, (0.0, 0.0, 0.5))  # source looks the other way: q_z < 0 for every plane
    far = _pose(0.0, (100.0, 0.0, 0.0))  # everything projects outside
    a = g.cost_volume(ref, srcs, world_T_ref, [behind, far], K, depths, method="reference")
    b = g.cost_volume(ref, srcs, world_T_ref, [behind, far], K, depths, method="fused")
    assert torch.allclose(a, b, rtol=0, atol=1e-12)
    outside = g.cost_volume(ref, srcs[:1], world_T_ref, [far], K, depths, method="fused")
    assert torch.count_nonzero(outside) == 0


def test_auto_picks_fused_on_cpu_and_reference_when_poses_need_gradients():
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=1)
    assert g.cost_volume(ref, srcs, world_T_ref, world_T_srcs, K, depths).is_contiguous(
        memory_format=torch.channels_last)
    pose = world_T_ref.clone().requires_grad_()
    cost = g.cost_volume(ref, srcs, pose, world_T_srcs, K, depths)
    assert cost.is_contiguous()  # the reference path's NCHW output, differentiable in the pose
    assert torch.autograd.grad(cost.sum(), pose)[0].abs().sum() > 0
    with pytest.raises(ValueError, match="method"):
        g.cost_volume(ref, srcs, world_T_ref, world_T_srcs, K, depths, method="bogus")  # type: ignore[arg-type]


def test_bad_shapes_are_named():
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=1)
    with pytest.raises(ValueError, match=r"src_features\[1\]"):
        fused_cost_volume(ref, [srcs[0], srcs[1][..., :-1]], world_T_ref, world_T_srcs, K, depths)
    with pytest.raises(ValueError, match="measurement frame"):
        fused_cost_volume(ref, srcs, world_T_ref, world_T_srcs[:1], K, depths)


@pytest.mark.shared
def test_hololens_features_equal_reference():
    """Real features: the bundled pair network's FPN features of HoloLens frames, the scene's poses and K."""
    from _conformance import fixture, image_tensor, pose_tensor
    from videomvs.weights import bundled_weights, load_weights

    ref_fx = fixture("pairnet_hololens.npz")
    model = load_weights(bundled_weights("pair"), network="pair")
    kf = int(ref_fx["keyframe_index"][0])
    meas = [int(j) for j in ref_fx["measurement_index"][0] if j >= 0]
    K_half = torch.from_numpy(ref_fx["K_full"])[None].clone()
    K_half[:, :2] /= 2
    with torch.inference_mode():
        half = model.features(image_tensor(kf))[0]
        src_halves = [model.features(image_tensor(j))[0] for j in meas]
        args = (half, src_halves, pose_tensor(kf), [pose_tensor(j) for j in meas], K_half, model.depth_planes(half))
        fused = g.cost_volume(*args, method="fused")
        reference = g.cost_volume(*args, method="reference")
        exact = g.cost_volume(*[a.double() if isinstance(a, torch.Tensor) else [x.double() for x in a]
                                for a in args], method="reference")
    assert _rel(fused, exact) <= 1e-5
    assert _rel(fused, reference) <= 2 * _rel(reference, exact) + 1e-6


def test_kernels_leave_torch_threads_alone():
    """Numba's OpenMP layer would share torch's runtime and reset its thread count (seen: 1 → 2)."""
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        fused_cost_volume(*_case(dtype=torch.float32))
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(previous)


def test_every_registered_kernel_computes_the_same_cost_volume():
    """One interface: every kernel of geometry.cost_volume.KERNELS gives the reference's values (float64, two
    frames, batch 2, both grid normalisations); auto picks the fused kernel for constant CPU geometry and the
    reference one when a pose needs a gradient; an unknown name is refused with the list of kernels."""
    from videomvs.geometry import cost_volumes as cv

    assert set(cv.KERNELS) >= {"fused", "reference", "gathered"}
    for official_grid in (True, False):
        args = _case(batch=2, channels=6, height=9, width=12, frames=2, n_planes=5, seed=3)
        want = g.cost_volume(*args, official_grid=official_grid, method="reference")
        for name in cv.KERNELS:
            got = g.cost_volume(*args, official_grid=official_grid, method=name)
            assert got.shape == want.shape and torch.allclose(got, want, rtol=1e-9, atol=1e-12), name
    ref, srcs, world_T_ref, world_T_srcs, K, depths = _case(batch=1, channels=4, height=6, width=8,
                                                            frames=1, n_planes=3)
    calls = []
    for name in ("fused", "reference"):
        kernel = cv.KERNELS[name]
        original = kernel.compute
        kernel.compute = lambda *a, _n=name, _o=original: calls.append(_n) or _o(*a)
    try:
        g.cost_volume(ref, srcs, world_T_ref, world_T_srcs, K, depths)
        g.cost_volume(ref, srcs, world_T_ref.clone().requires_grad_(True), world_T_srcs, K, depths)
    finally:
        for name in ("fused", "reference"):
            del cv.KERNELS[name].compute
    assert calls == ["fused", "reference"]
    with pytest.raises(ValueError, match="'gathered'"):
        g.cost_volume(ref, srcs, world_T_ref, world_T_srcs, K, depths, method="grid")
