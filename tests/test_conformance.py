"""Conformance with the official DeepVideoMVS networks (../shared/conformance, its README is the specification).

Official-format weight folders are built from the fixture's recipe, converted with ``videomvs import-official``,
and the networks are fed the fixture's keyframes and measurement frames. Tolerances are the fixture's.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

from _conformance import (
    FIXTURE,
    build_official_weights,
    fixture,
    image_tensor,
    max_abs_rel_to_max,
    pose_tensor,
    rel_error,
)
from videomvs.models import FusionState
from videomvs.models.fpn import FeaturePyramid
from videomvs.models.inference import for_inference, resolve_precision
from videomvs.official import convert_official_state, read_official_file
from videomvs.weights import load_weights, read_metadata

SCALES = ["one_sixteen", "one_eight", "quarter", "half"]  # DepthOutput.depths[0..3]

pytestmark = pytest.mark.shared  # every test reads ../shared/conformance (and the HoloLens scene)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch.set_num_threads(2)
    return build_official_weights(tmp_path_factory.mktemp("official"))


@pytest.fixture(scope="module")
def pairnet(weights):
    return load_weights(weights["pair"], network="pair")


@pytest.fixture(scope="module")
def fusionnet(weights):
    return load_weights(weights["fusion"], network="fusion")


def _inputs(ref: dict, p: int):
    kf = int(ref["keyframe_index"][p])
    meas = [int(j) for j in ref["measurement_index"][p] if j >= 0]
    assert len(meas) == int(ref["n_measurement"][p])
    K = torch.from_numpy(ref["K_full"])[None]
    pose = torch.from_numpy(ref["keyframe_pose"][p])[None]
    np.testing.assert_array_equal(pose.numpy()[0], pose_tensor(kf).numpy()[0])  # our float32 pose = theirs
    return image_tensor(kf), [image_tensor(j) for j in meas], pose, [pose_tensor(j) for j in meas], K


def _check_depth(pred_b1hw: torch.Tensor, ref_hw: np.ndarray, what: str, max_tol=1e-2, median_tol=3e-4):
    r = rel_error(pred_b1hw[0, 0].numpy(), ref_hw)
    assert r.max() <= max_tol and np.median(r) <= median_tol, f"{what}: max r {r.max():.3g}, median {np.median(r):.3g}"


def test_import_official_writes_metadata(weights):
    for network, path in weights.items():
        meta = read_metadata(path)
        assert meta["network"] == network
        assert meta["arch"]["n_planes"] == 64 and meta["arch"]["hyper_channels"] == 32
        assert "official" in meta["provenance"]["source"]


@pytest.mark.parametrize(
    "file, prefix, sha_key",
    [("official_fpn/1_feature_pyramid", "features_", "sha256"),
     ("official_fpn/pairnet/1_feature_pyramid", "pairnet_features_", "pairnet_sha256")],
)
def test_real_official_fpn_file(file, prefix, sha_key):
    ref = fixture("fpn_check.npz")
    path = FIXTURE / file
    assert hashlib.sha256(path.read_bytes()).hexdigest() == str(ref[sha_key])
    state = convert_official_state({"1_feature_pyramid": read_official_file(path)})
    fpn = FeaturePyramid()
    fpn.load_state_dict({k.removeprefix("feature_pyramid."): v for k, v in state.items()}, strict=True)
    with torch.inference_mode():
        outs = fpn([torch.from_numpy(ref[f"layer{i}"]) for i in range(1, 6)])
    compared = 0
    for out, name in zip(outs, ["half", "quarter", "one_eight", "one_sixteen"]):
        key = f"{prefix}{name}"
        if key in ref:
            assert max_abs_rel_to_max(out.numpy(), ref[key]) <= 1e-5, key
            compared += 1
    assert compared >= 3


PRECISIONS = ["float32-exact", "float32"]
"""The network as it is, and prepared (BatchNorms folded, activations fused, packed channels-last convolutions):
both within the fixture's tolerances."""


@pytest.mark.slow
@pytest.mark.parametrize("precision", PRECISIONS)
def test_pairnet_every_prediction(pairnet, precision):
    pairnet = for_inference(pairnet, resolve_precision(precision))
    ref = fixture("pairnet_hololens.npz")
    assert len(ref["keyframe_index"]) == 12
    with torch.inference_mode():
        for p in range(12):
            image, srcs, pose, src_poses, K = _inputs(ref, p)
            if p == 0:
                assert np.abs(image[0].numpy() - ref["image_0"]).max() <= 1e-5
            out = pairnet(image, srcs, pose, src_poses, K)
            _check_depth(out.depth.depth_full, ref["depth"][p], f"pairnet prediction {p}")
            if p <= 1:
                assert max_abs_rel_to_max(out.extras["bottleneck"][0].numpy(), ref[f"bottleneck_{p}"]) <= 1e-3
                for i, scale in enumerate(SCALES):
                    got = out.depth.depths[i][0, 0].numpy()
                    assert max_abs_rel_to_max(got, ref[f"depth_{scale}_{p}"]) <= 1e-3, scale
            if p == 0:
                feats = pairnet.features(image)[0][0].numpy()
                assert max_abs_rel_to_max(feats, ref["feature_half_0"]) <= 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("precision", PRECISIONS)
def test_fusionnet_stepwise_every_prediction(fusionnet, precision):
    """Step-wise protocol: each step starts from the fixture's previous depth, pose, hidden and cell."""
    fusionnet = for_inference(fusionnet, resolve_precision(precision))
    ref = fixture("fusionnet_hololens.npz")
    with torch.inference_mode():
        for p in range(12):
            image, srcs, pose, src_poses, K = _inputs(ref, p)
            state = None
            if p > 0:
                state = FusionState(
                    hidden=torch.from_numpy(ref["hidden"][p - 1])[None],
                    cell=torch.from_numpy(ref["cell"][p - 1])[None],
                    depth_b1hw=torch.from_numpy(ref["depth"][p - 1])[None, None],
                    world_T_cam=torch.from_numpy(ref["keyframe_pose"][p - 1])[None],
                )
            out = fusionnet(image, srcs, pose, src_poses, K, state=state)
            _check_depth(out.depth.depth_full, ref["depth"][p], f"fusionnet prediction {p}")
            for key in ("hidden", "cell"):
                got = getattr(out.state, key)[0].numpy()
                assert np.abs(got - ref[key][p]).max() <= 1e-3 * np.abs(ref[key][p]).max(), f"{key} {p}"
            if p > 0:
                wd = out.extras["warp_depth"][0, 0].numpy()
                rw = ref["warp_depth"][p]
                assert np.all(np.abs(wd - rw) <= 1e-5 * np.abs(rw) + 1e-6), f"warp_depth {p}"
            if p <= 1:
                for key in ("cost_volume", "bottleneck"):
                    assert max_abs_rel_to_max(out.extras[key][0].numpy(), ref[f"{key}_{p}"]) <= 1e-3, f"{key}_{p}"
                for i, scale in enumerate(SCALES):
                    got = out.depth.depths[i][0, 0].numpy()
                    assert max_abs_rel_to_max(got, ref[f"depth_{scale}_{p}"]) <= 1e-3, f"{scale} {p}"
            if p == 1:
                half = out.extras["warp_depth_half"][0, 0].numpy()
                rh = ref["warp_depth_half_1"]
                assert np.count_nonzero(np.abs(half - rh) > 1e-5 * np.abs(rh)) <= 40
                warped = out.extras["hidden_warped"][0].numpy()
                assert max_abs_rel_to_max(warped, ref["hidden_warped_1"]) <= 1e-3
                assert np.abs(image[0].numpy() - ref["image_1"]).max() <= 1e-5


@pytest.mark.slow
def test_fusionnet_end_to_end_float64(weights):
    """Free-running float64 over all 12 predictions against the official float64 run (max r ≤ 1e-5)."""
    model = load_weights(weights["fusion"], dtype=torch.float64)
    ref = fixture("fusionnet_hololens.npz")
    ref64 = fixture("fusionnet_hololens_float64.npz")
    np.testing.assert_array_equal(ref64["keyframe_index"], ref["keyframe_index"])
    state = None
    with torch.inference_mode():
        for p in range(12):
            image, srcs, pose, src_poses, K = (x.double() if isinstance(x, torch.Tensor) else [s.double() for s in x]
                                                for x in _inputs(ref, p))
            out = model(image, srcs, pose, src_poses, K, state=state)
            state = out.state
            r = rel_error(out.depth.depth_full[0, 0].float().numpy(), ref64["depth"][p])
            assert r.max() <= 1e-5, f"prediction {p}: max r {r.max():.3g}"


def test_a_wrong_detail_is_caught(pairnet, fusionnet):
    """The tolerances discriminate: align_corners-style grid and a nearest-wins z-buffer both fail them."""
    ref = fixture("pairnet_hololens.npz")
    image, srcs, pose, src_poses, K = _inputs(ref, 0)
    pairnet.arch.official_grid = False
    try:
        with torch.inference_mode():
            out = pairnet(image, srcs, pose, src_poses, K)
    finally:
        pairnet.arch.official_grid = True
    r = rel_error(out.depth.depth_full[0, 0].numpy(), ref["depth"][0])
    assert r.max() > 1e-2 or np.median(r) > 3e-4
    fref = fixture("fusionnet_hololens.npz")
    state = FusionState(torch.from_numpy(fref["hidden"][0])[None], torch.from_numpy(fref["cell"][0])[None],
                        torch.from_numpy(fref["depth"][0])[None, None], torch.from_numpy(fref["keyframe_pose"][0])[None])
    fusionnet.arch.zbuffer_keep = "nearest"
    try:
        with torch.inference_mode():
            half, _ = fusionnet.depth_hypothesis(state, torch.from_numpy(fref["keyframe_pose"][1])[None],
                                                 torch.from_numpy(fref["K_full"])[None], (256, 320))
    finally:
        fusionnet.arch.zbuffer_keep = "farthest"
    rh = fref["warp_depth_half_1"]
    assert np.count_nonzero(np.abs(half[0, 0].numpy() - rh) > 1e-5 * np.abs(rh)) > 40
