"""Shared fixtures: the shared read-only data folder, the HoloLens scene, and a tiny-scene writer.

Tests that read ``../shared`` (beside the checkout) carry the ``shared`` marker: explicitly, or because they use
the ``shared_dir`` / ``hololens_dir`` fixtures. Without ``../shared`` they are skipped with a reason naming the
folder, and everything else still runs. With ``VIDEOMVS_REQUIRE_SHARED=1`` (what CI sets, ``.ci/run``) such a
test fails instead of being skipped, so that CI cannot pass with the conformance tests silently left out.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pytest

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"
REQUIRE_SHARED_ENV = "VIDEOMVS_REQUIRE_SHARED"
SHARED_SKIP_REASON = f"needs the shared data folder {SHARED_DIR} (absent; see README, Development)"
_SHARED_FIXTURES = frozenset({"shared_dir", "hololens_dir"})


def shared_required() -> bool:
    """Whether ``VIDEOMVS_REQUIRE_SHARED`` asks that no test is skipped for a missing ``../shared``."""
    return os.environ.get(REQUIRE_SHARED_ENV, "").strip().lower() not in ("", "0", "false", "no")


def require_shared() -> None:
    """Skip the calling test when ``../shared`` is absent (fail instead under ``VIDEOMVS_REQUIRE_SHARED=1``)."""
    if SHARED_DIR.is_dir():
        return
    if shared_required():
        pytest.fail(f"{SHARED_SKIP_REASON}, and {REQUIRE_SHARED_ENV}=1 requires it", pytrace=False)
    pytest.skip(SHARED_SKIP_REASON)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _SHARED_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.shared)


def pytest_runtest_setup(item: pytest.Item) -> None:
    if item.get_closest_marker("shared") is not None:
        require_shared()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    """Under ``VIDEOMVS_REQUIRE_SHARED=1`` any skip whose reason names the shared folder becomes a failure."""
    outcome = yield
    report = outcome.get_result()
    if report.skipped and shared_required() and not hasattr(report, "wasxfail"):
        reason = str(report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr)
        if str(SHARED_DIR) in reason or "../shared" in reason:
            report.outcome = "failed"
            report.longrepr = f"skipped for a missing shared folder, but {REQUIRE_SHARED_ENV}=1: {reason}"

TINY_W, TINY_H = 16, 12
TINY_K = np.array([[20.0, 0.0, 7.5], [0.0, 21.0, 5.5], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """``../shared`` beside the repository root (read-only data and conformance fixtures); skips without it."""
    require_shared()
    return SHARED_DIR


@pytest.fixture(scope="session")
def hololens_dir(shared_dir: Path) -> Path:
    """The real HoloLens scene ``shared/data/hololens-000`` (373 frames, 540×360)."""
    path = shared_dir / "data" / "hololens-000"
    assert (path / "poses.txt").is_file(), f"{path} is missing"
    return path


def translation_poses(n: int, step: Sequence[float] = (0.12, 0.0, 0.0)) -> np.ndarray:
    """``(n, 4, 4)`` camera-to-world poses with identity rotation, moving by ``step`` metres per frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.arange(n)[:, None] * np.asarray(step, dtype=np.float64)[None, :]
    return poses


def write_poses(path: Path, poses: np.ndarray) -> None:
    """Write ``(N, 4, 4)`` poses in the official ``poses.txt`` format (one row-major pose per line)."""
    lines = [" ".join(f"{v:.18e}" for v in pose.reshape(-1)) for pose in poses]
    path.write_text("\n".join(lines) + "\n")


def write_tiny_scene(
    root: Path,
    *,
    n: int = 4,
    width: int = TINY_W,
    height: int = TINY_H,
    depth: bool = True,
    depth_mm: int | None = None,
    poses: np.ndarray | None = None,
    image_ext: str = ".png",
    K: np.ndarray | None = None,
) -> Path:
    """Write a small valid scene (``images/``, ``depth/``, ``poses.txt``, ``K.txt``) and return its folder.

    Images are ``00000.png`` … with a deterministic colour pattern; depth is ``depth_mm`` everywhere when given,
    else 1000 + 100·i mm plus a column ramp, with one zero pixel. Poses default to a 0.12 m/frame translation.
    """
    import cv2

    root.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(exist_ok=True)
    rng = np.random.default_rng(0)
    order = list(range(n))[::-1]  # write out of order: the loader must sort
    for i in order:
        rgb = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
        rgb[0, 0] = (255, 0, 0)  # pure red top-left pixel, to check the channel order
        ok, buf = cv2.imencode(image_ext, np.ascontiguousarray(rgb[..., ::-1]))
        assert ok
        (root / "images" / f"{i:05d}{image_ext}").write_bytes(buf.tobytes())
    if depth:
        (root / "depth").mkdir(exist_ok=True)
        for i in order:
            if depth_mm is not None:
                d = np.full((height, width), depth_mm, dtype=np.uint16)
            else:
                d = (1000 + 100 * i + 10 * np.arange(width)[None, :] + np.zeros((height, 1))).astype(np.uint16)
                d[0, 0] = 0
            ok, buf = cv2.imencode(".png", d)
            assert ok
            (root / "depth" / f"{i:05d}.png").write_bytes(buf.tobytes())
    write_poses(root / "poses.txt", translation_poses(n) if poses is None else poses)
    K = TINY_K if K is None else K
    (root / "K.txt").write_text("\n".join(" ".join(f"{v:.18e}" for v in row) for row in K) + "\n")
    return root


@pytest.fixture
def scene_factory(tmp_path: Path) -> Callable[..., Path]:
    """``make(name="scene", **kw)`` writes a tiny valid scene under ``tmp_path`` (see :func:`write_tiny_scene`)."""

    def make(name: str = "scene", **kw) -> Path:
        return write_tiny_scene(tmp_path / name, **kw)

    return make


def randomise_batchnorms(model) -> None:
    """Give every BatchNorm2d of ``model`` non-trivial statistics and affine parameters (seeded), so that folding
    them into the convolutions changes the weights measurably."""
    import torch

    gen = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=gen))
            m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=gen))
            m.weight.data.copy_(1 + 0.1 * torch.randn(m.weight.shape, generator=gen))
            m.bias.data.copy_(0.1 * torch.randn(m.bias.shape, generator=gen))
