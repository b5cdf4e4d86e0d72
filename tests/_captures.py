"""Small synthetic captures written in the phone apps' own formats, for the capture converter tests.

Everything here is written from a rendered synthetic scene, independently of the converters: the ARKit camera
axes (``world_T_cam_cv · diag(1, −1, −1, 1)``, its own inverse), ARKitScenes' world-to-camera angle-axis lines,
the apps' file names and units. A converter that reads these files back must reproduce the synthetic poses, K and
depth (``assert_round_trip``).
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from videomvs.synthetic import SyntheticConfig, SyntheticScene

CV_TO_ARKIT = np.diag([1.0, -1.0, -1.0, 1.0])
W, H = 64, 48
DEPTH_DOWN = 2  # phone depth is a lower-resolution map of the same field of view


@dataclass
class Capture:
    """A rendered synthetic capture: K (W×H), OpenCV camera-to-world poses, RGB images and depth in metres."""

    K: np.ndarray
    world_T_cam: np.ndarray
    images: list[np.ndarray]
    depth_m: list[np.ndarray]
    fps: float = 10.0

    def __len__(self) -> int:
        return len(self.images)

    def depth_mm(self, i: int) -> np.ndarray:
        """Depth of frame i in uint16 mm at the phone's depth resolution (every DEPTH_DOWN-th pixel)."""
        d = self.depth_m[i][::DEPTH_DOWN, ::DEPTH_DOWN]
        return np.where(np.isfinite(d) & (d > 0), np.round(d * 1000), 0).astype(np.uint16)

    def arkit_pose(self, i: int) -> np.ndarray:
        """Camera-to-world in ARKit camera axes (+y up, looking down −z)."""
        return self.world_T_cam[i] @ CV_TO_ARKIT


def render_capture(n: int = 8, seed: int = 3, width: int = W, height: int = H) -> Capture:
    """``n`` frames of a procedural synthetic room at 10 fps, moving fast enough for several keyframes."""
    scene = SyntheticScene(SyntheticConfig(seed=seed, n_frames=n, width=width, height=height, texture_size=32,
                                           fps=10.0, min_speed=1.0, max_speed=1.5, noise_std=0.0))
    images, depths = [], []
    for i in range(n):
        image, depth = scene.render(i)
        images.append(image)
        depths.append(depth)
    return Capture(scene.K_33.copy(), scene.world_T_cam.copy(), images, depths)


def confidence_map(shape: tuple[int, int]) -> np.ndarray:
    """ARKit confidence 2 everywhere except a low-confidence (0) block in the top-left corner."""
    conf = np.full(shape, 2, np.uint8)
    conf[:4, :4] = 0
    return conf


def _jpeg(image_rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
    assert ok
    return data.tobytes()


def _png(array: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", array)
    assert ok
    return data.tobytes()


# ---------------------------------------------------------------------------------------------------------------
def write_3dscannerapp(root: Path, cap: Capture, no_image: tuple[int, ...] = ()) -> Path:
    """An "All Data" export: frame_NNNNN.json/.jpg, depth_/conf_NNNNN.png, info.json."""
    root.mkdir(parents=True)
    for i in range(len(cap)):
        stem = f"{i:05d}"
        (root / f"frame_{stem}.json").write_text(json.dumps({
            "cameraPoseARFrame": cap.arkit_pose(i).reshape(-1).tolist(), "intrinsics": cap.K.reshape(-1).tolist(),
            "time": 1000.0 + i / cap.fps, "frame_index": i, "motionQuality": 1.0}))
        if i not in no_image:
            (root / f"frame_{stem}.jpg").write_bytes(_jpeg(cap.images[i]))
        (root / f"depth_{stem}.png").write_bytes(_png(cap.depth_mm(i)))
        (root / f"conf_{stem}.png").write_bytes(_png(confidence_map(cap.depth_mm(i).shape)))
    (root / "info.json").write_text(json.dumps({"title": "synthetic-scan", "device": "test"}))
    return root


def write_mp4(path: Path, images: list[np.ndarray], fps: float) -> None:
    """An H.264 mp4 of the frames (yuv444p would be closer; the players' yuv420p is what phones write)."""
    import imageio_ffmpeg

    h, w = images[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, quality=10, macro_block_size=1,
                                         output_params=["-g", "1"])
    writer.send(None)
    for image in images:
        writer.send(np.ascontiguousarray(image))
    writer.close()


def _quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
    tr = np.trace(R)
    if tr > 0:
        s = 2 * math.sqrt(1 + tr)
        return (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2 * math.sqrt(1 + R[i, i] - R[j, j] - R[k, k])
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = s / 4
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return tuple(q)


def write_strayscanner(root: Path, cap: Capture, video_frames: int | None = None) -> Path:
    """A Stray Scanner recording: rgb.mp4, depth/, confidence/, odometry.csv (OpenCV axes), camera_matrix.csv."""
    (root / "depth").mkdir(parents=True)
    (root / "confidence").mkdir()
    n_video = len(cap) if video_frames is None else video_frames
    write_mp4(root / "rgb.mp4", cap.images[:n_video], cap.fps)
    lines = ["timestamp, frame, x, y, z, qx, qy, qz, qw"]
    for i in range(len(cap)):
        (root / "depth" / f"{i:06d}.png").write_bytes(_png(cap.depth_mm(i)))
        (root / "confidence" / f"{i:06d}.png").write_bytes(_png(confidence_map(cap.depth_mm(i).shape)))
        T = cap.world_T_cam[i]  # the app writes ARKit's pose turned 180° about the camera x axis: OpenCV axes
        values = [50.0 + i / cap.fps, f"{i:06d}", *T[:3, 3], *_quat_xyzw(T[:3, :3])]
        lines.append(", ".join(v if isinstance(v, str) else repr(float(v)) for v in values))
    (root / "odometry.csv").write_text("\n".join(lines) + "\n")
    (root / "camera_matrix.csv").write_text("\n".join(",".join(repr(float(v)) for v in row) for row in cap.K) + "\n")
    return root


def write_record3d(path: Path, cap: Capture, codec: str = "lzfse") -> Path:
    """A Record3D .r3d (zip): metadata JSON, rgbd/N.jpg, rgbd/N.depth and rgbd/N.conf (compressed)."""
    import liblzfse
    import lz4.frame

    compress = liblzfse.compress if codec == "lzfse" else lz4.frame.compress
    dh, dw = cap.depth_mm(0).shape
    poses = []
    for i in range(len(cap)):
        T = cap.arkit_pose(i)
        poses.append([*_quat_xyzw(T[:3, :3]), *T[:3, 3]])
    meta = {"K": cap.K.T.reshape(-1).tolist(), "w": W, "h": H, "dw": dw, "dh": dh, "fps": int(cap.fps),
            "poses": poses, "frameTimestamps": [i / cap.fps for i in range(len(cap))], "cameraType": 1}
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        zf.writestr("metadata", json.dumps(meta))
        for i in range(len(cap)):
            zf.writestr(f"rgbd/{i}.jpg", _jpeg(cap.images[i]))
            zf.writestr(f"rgbd/{i}.depth", compress((cap.depth_mm(i) / 1000.0).astype(np.float32).tobytes()))
            zf.writestr(f"rgbd/{i}.conf", compress(confidence_map((dh, dw)).tobytes()))
    path.write_bytes(buffer.getvalue())
    return path


def write_arkitscenes(root: Path, cap: Capture, video_id: str = "41069025") -> Path:
    """An ARKitScenes sequence: lowres_wide/, lowres_depth/, confidence/, lowres_wide_intrinsics/, .traj."""
    seq = root / video_id
    for sub in ("lowres_wide", "lowres_depth", "confidence", "lowres_wide_intrinsics"):
        (seq / sub).mkdir(parents=True)
    lines = []
    K = cap.K
    for i in range(len(cap)):
        stamp = f"{100 + i / cap.fps:.3f}"
        name = f"{video_id}_{stamp}"
        (seq / "lowres_wide" / f"{name}.png").write_bytes(_png(cv2.cvtColor(cap.images[i], cv2.COLOR_RGB2BGR)))
        depth_full = cv2.resize(cap.depth_mm(i), (W, H), interpolation=cv2.INTER_NEAREST)
        (seq / "lowres_depth" / f"{name}.png").write_bytes(_png(depth_full))
        conf_full = cv2.resize(confidence_map(cap.depth_mm(i).shape), (W, H), interpolation=cv2.INTER_NEAREST)
        (seq / "confidence" / f"{name}.png").write_bytes(_png(conf_full))
        (seq / "lowres_wide_intrinsics" / f"{name}.pincam").write_text(
            f"{W} {H} " + " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])) + "\n")
        cam_T_world = np.linalg.inv(cap.world_T_cam[i])  # the .traj holds world -> camera (OpenCV axes)
        rvec = cv2.Rodrigues(cam_T_world[:3, :3])[0].reshape(3)
        lines.append(" ".join([stamp, *(repr(float(v)) for v in (*rvec, *cam_T_world[:3, 3]))]))
    (seq / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    return seq


def write_tum_trajectory(path: Path, cap: Capture, t0: float = 1000.0, axes: str = "opencv") -> Path:
    """``timestamp tx ty tz qx qy qz qw`` camera-to-world lines, one per frame at the capture's frame rate."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(len(cap)):
        T = cap.world_T_cam[i] if axes == "opencv" else cap.arkit_pose(i)
        lines.append(" ".join(repr(float(v)) for v in (t0 + i / cap.fps, *T[:3, 3], *_quat_xyzw(T[:3, :3]))))
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------------------------
def assert_round_trip(scene, cap: Capture, indices: list[int], K_scale: tuple[float, float] = (1.0, 1.0),
                      depth: bool = True, pose_atol: float = 1e-6) -> None:
    """The converted scene reproduces the synthetic poses, K and (at the depth map's own pixels) depth."""
    from videomvs.data.scene import read_depth_u16

    assert [int(Path(n).stem) for n in scene.names] == indices
    np.testing.assert_allclose(scene.world_T_cam, cap.world_T_cam[indices], atol=pose_atol)
    K = cap.K.copy()
    K[0] *= K_scale[0]
    K[1] *= K_scale[1]
    K[2] = (0, 0, 1)
    np.testing.assert_allclose(scene.K, K, rtol=1e-6, atol=1e-6)
    if depth:
        for k, i in enumerate(indices):
            got = read_depth_u16(scene.depth_paths[k])
            want = cap.depth_mm(i).astype(np.int32)
            want[:4, :4] = 0  # the low-confidence block is dropped (default --min-confidence 1)
            np.testing.assert_array_equal(got[::DEPTH_DOWN, ::DEPTH_DOWN], want)


def assert_consistent(scene, wrong: str = "flip") -> None:
    """The converted poses agree with the depth across views, and a wrong convention would not: the camera's
    y/z axes flipped (ARKit axes read as OpenCV), or (``wrong="invert"``) world-to-camera read as camera-to-world."""
    from videomvs.capture_checks import FLIP_YZ, GOOD_AGREEMENT, pose_agreement, wide_pairs

    poses = list(scene.world_T_cam)
    depths = [scene.depth(i) for i in range(len(scene))]
    pairs = wide_pairs(scene.world_T_cam)
    assert pose_agreement(depths, poses, scene.K, pairs) > 0.9
    bad = [p @ FLIP_YZ for p in poses] if wrong == "flip" else [np.linalg.inv(p) for p in poses]
    assert pose_agreement(depths, bad, scene.K, pairs) < GOOD_AGREEMENT


def cli_error(capsys, args: list[str]) -> str:
    """Run the CLI expecting exit status 2 and exactly one error line; returns it."""
    from videomvs.cli import main

    assert main(args) == 2
    err = [line for line in capsys.readouterr().err.replace("\r", "\n").splitlines() if "error:" in line]
    assert len(err) == 1, err
    return err[0]
