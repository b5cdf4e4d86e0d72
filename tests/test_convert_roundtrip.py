"""Real-data round trips: the HoloLens scene exported to COLMAP and nerfstudio formats, converted back.

The export is written here, independently of the converters (a matrix -> quaternion routine, the OpenCV -> OpenGL
axis flip, COLMAP's +0.5 pixel convention), so the conversion back must reproduce poses.txt, K.txt and the images.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from videomvs.convert import convert
from videomvs.convert.common import ConvertOptions
from videomvs.data.scene import load_scene, read_depth_u16, read_image_rgb

N = 4


def quaternion_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (Shepperd's method, largest diagonal term first)."""
    tr = np.trace(R)
    cands = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        w = 0.5 * np.sqrt(1 + tr)
        return w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)
    i, j, m = [(0, 1, 2), (1, 2, 0), (2, 0, 1)][k - 1]
    q = np.zeros(4)
    q[1 + i] = 0.5 * np.sqrt(1 + R[i, i] - R[j, j] - R[m, m])
    s = 4 * q[1 + i]
    q[0] = (R[m, j] - R[j, m]) / s
    q[1 + j] = (R[j, i] + R[i, j]) / s
    q[1 + m] = (R[m, i] + R[i, m]) / s
    return tuple(q)


def test_colmap_roundtrip(tmp_path, hololens_dir):
    src = load_scene(hololens_dir, max_frames=N, check_files=False)
    K = src.K
    proj = tmp_path / "holo"
    (proj / "sparse" / "0").mkdir(parents=True)
    (proj / "images").mkdir()
    (proj / "sparse" / "0" / "cameras.txt").write_text(
        f"1 PINHOLE {src.image_size[0]} {src.image_size[1]} "
        + " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)) + "\n")
    lines = []
    for i in range(N):
        shutil.copy(src.image_paths[i], proj / "images" / src.names[i])
        cam_T_world = np.linalg.inv(src.world_T_cam[i])
        q = quaternion_from_matrix(cam_T_world[:3, :3])
        t = cam_T_world[:3, 3]
        numbers = " ".join(repr(float(v)) for v in (*q, *t))
        lines += [f"{i + 1} {numbers} 1 {src.names[i]}", ""]
    (proj / "sparse" / "0" / "images.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    convert("colmap", proj, out, ConvertOptions(), log=lambda s: None)
    back = load_scene(out)
    np.testing.assert_allclose(back.K, K, atol=1e-9)
    # the HoloLens rotations are orthonormal to ~1e-5 only; the quaternion round trip orthonormalises them
    np.testing.assert_allclose(back.world_T_cam, src.world_T_cam[:N], atol=1e-4)
    np.testing.assert_array_equal(read_image_rgb(back.image_paths[2]), read_image_rgb(src.image_paths[2]))


def test_nerfstudio_roundtrip(tmp_path, hololens_dir):
    src = load_scene(hololens_dir, max_frames=N, check_files=False)
    K = src.K
    cap = tmp_path / "holo"
    (cap / "images").mkdir(parents=True)
    (cap / "depth").mkdir()
    frames = []
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes
    for i in range(N):
        shutil.copy(src.image_paths[i], cap / "images" / src.names[i])
        shutil.copy(src.depth_paths[i], cap / "depth" / src.names[i])
        frames.append({"file_path": f"images/{src.names[i]}", "depth_file_path": f"depth/{src.names[i]}",
                       "transform_matrix": (src.world_T_cam[i] @ flip).tolist()})
    meta = {"w": src.image_size[0], "h": src.image_size[1], "fl_x": K[0, 0], "fl_y": K[1, 1],
            "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5, "frames": frames[::-1]}
    (cap / "transforms.json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    convert("nerfstudio", cap, out, ConvertOptions(), log=lambda s: None)
    back = load_scene(out, require_depth=True)
    np.testing.assert_allclose(back.K, K, atol=1e-9)
    np.testing.assert_allclose(back.world_T_cam, src.world_T_cam[:N], atol=1e-12)
    np.testing.assert_array_equal(read_depth_u16(back.depth_paths[3]), read_depth_u16(src.depth_paths[3]))
