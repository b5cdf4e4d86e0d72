"""``videomvs fuse PRED_DIR SCENE --out DIR``: TSDF-fuse depth maps into a coloured mesh."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Iterator

import numpy as np
import tyro

MESH_FILE = "mesh.ply"
POINTS_FILE = "points.ply"
PREVIEW_FILE = "mesh_preview.png"
SUMMARY_FILE = "fuse.json"


@dataclass
class FuseConfig:
    """TSDF-fuse the predicted depth maps of PRED_DIR (or, with --ground-truth, the scene's own depth) into
    DIR/mesh.ply, DIR/points.ply, a preview DIR/mesh_preview.png and a summary DIR/fuse.json.

    Predictions are fused at network resolution with their own K and poses; the colour is the scene image
    resized to that resolution. With --ground-truth the scene's depth maps of the same frames are fused at
    their own resolution (every frame of the scene, or a --max-frames prefix, if PRED_DIR has no
    predictions.npz: pass any path, e.g. "-").
    """

    pred_dir: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="PRED_DIR")]]
    """Folder with predictions.npz (names, depth, K, world_T_cam), as written by videomvs predict. With
    --ground-truth and no predictions.npz there (e.g. "-"), every scene frame (or --max-frames) is fused."""
    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt; depth/ for --ground-truth)."""
    out: Annotated[Path, tyro.conf.arg(metavar="DIR")]
    """Output folder."""
    voxel: float = 0.04
    """Voxel size in metres."""
    max_depth: float = 3.0
    """Depth beyond this many metres is not fused."""
    trunc: Annotated[float | None, tyro.conf.arg(metavar="M")] = None
    """SDF truncation distance in metres (default: 3 × voxel)."""
    ground_truth: bool = False
    """Fuse the scene's ground-truth depth instead of the predictions."""
    max_frames: Annotated[int | None, tyro.conf.arg(metavar="N")] = None
    """Fuse only the first N frames (of the predictions, or of the scene)."""
    progressive: Annotated[int, tyro.conf.arg(metavar="K")] = 0
    """Also save DIR/progressive/mesh_XXXXX.ply after every K fused frames (XXXXX = frames so far); 0: off."""
    preview: bool = True
    """Render DIR/mesh_preview.png."""
    rerun: Annotated[Path | None, tyro.conf.arg(metavar="FILE.rrd")] = None
    """Also save a rerun recording of the mesh and the camera trajectory."""
    rerun_recording_id: str | None = None
    """Recording id of the .rrd (files with one id, e.g. this and `predict --rerun`, open as one recording)."""


@dataclass
class _Frame:
    name: str
    depth_hw: np.ndarray
    image_rgb: np.ndarray
    K_33: np.ndarray
    world_T_cam: np.ndarray


def _check_config(cfg: FuseConfig) -> None:
    from videomvs.errors import ConfigError

    if not cfg.voxel > 0:
        raise ConfigError(f"--voxel must be a positive length in metres, got {cfg.voxel}")
    if not cfg.max_depth > 0:
        raise ConfigError(f"--max-depth must be positive, got {cfg.max_depth}")
    if cfg.trunc is not None and not cfg.trunc > 0:
        raise ConfigError(f"--trunc must be positive, got {cfg.trunc}")
    if cfg.max_frames is not None and cfg.max_frames < 1:
        raise ConfigError(f"--max-frames must be at least 1, got {cfg.max_frames}")
    if cfg.progressive < 0:
        raise ConfigError(f"--progressive must be 0 (off) or a positive number of frames, got {cfg.progressive}")
    if cfg.out.exists() and not cfg.out.is_dir():
        raise ConfigError(f"--out {cfg.out} is a file; expected a folder")


def _frames(cfg: FuseConfig) -> tuple[list[str], Iterator[_Frame], np.ndarray, str]:
    """Names, a lazy frame iterator, the poses and a description of the depth source."""
    from videomvs.data.scene import load_scene
    from videomvs.recon.predictions import load_predictions, predictions_path

    has_predictions = predictions_path(cfg.pred_dir).is_file()
    scene = load_scene(cfg.scene, require_depth=cfg.ground_truth, check_files=False)
    if has_predictions or not cfg.ground_truth:
        preds = load_predictions(cfg.pred_dir)  # raises a clear error when missing
        n = len(preds) if cfg.max_frames is None else min(cfg.max_frames, len(preds))
        names = preds.names[:n]
        indices = [scene.index_of(name) for name in names]
    else:
        preds = None
        indices = list(range(len(scene) if cfg.max_frames is None else min(cfg.max_frames, len(scene))))
        names = [scene.names[i] for i in indices]

    if cfg.ground_truth:
        poses = scene.world_T_cam[indices]
        source = "ground-truth depth"
    else:
        assert preds is not None
        poses = preds.world_T_cam[: len(names)]
        source = f"predictions ({preds.depth.shape[2]}×{preds.depth.shape[1]})"

    def frames() -> Iterator[_Frame]:
        for k, (name, idx) in enumerate(zip(names, indices)):
            image = scene.image(idx)
            if cfg.ground_truth:
                yield _Frame(name, scene.depth(idx), image, scene.K, poses[k])
            else:
                assert preds is not None
                yield _Frame(name, preds.depth[k], image, preds.K, poses[k])

    return names, frames(), poses, source


def run(cfg: FuseConfig) -> int:
    from tqdm import tqdm

    from videomvs.errors import ConfigError
    from videomvs.io_utils import write_json_atomic, write_png_atomic
    from videomvs.recon._open3d import write_geometry_atomic
    from videomvs.recon.render import render_mesh_preview
    from videomvs.recon.tsdf import TSDFFusion

    _check_config(cfg)
    fusion = TSDFFusion(voxel=cfg.voxel, max_depth=cfg.max_depth, trunc=cfg.trunc)  # checks Open3D first
    names, frames, poses, source = _frames(cfg)
    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    progressive_files: list[str] = []
    for frame in tqdm(frames, total=len(names), desc="TSDF fusion", unit="frame"):
        fused = fusion.integrate(frame.depth_hw, frame.image_rgb, frame.K_33, frame.world_T_cam)
        if fused and cfg.progressive and fusion.n_integrated % cfg.progressive == 0:
            rel = f"progressive/mesh_{fusion.n_integrated:05d}.ply"
            write_geometry_atomic(out / rel, fusion.extract_mesh())
            progressive_files.append(rel)

    mesh = fusion.extract_mesh()
    if len(mesh.triangles) == 0:
        raise ConfigError(
            f"the fused mesh is empty: {fusion.n_integrated} frames of {source} had no surface within "
            f"--max-depth {cfg.max_depth} m (skipped for lost tracking: {fusion.n_skipped})"
        )
    write_geometry_atomic(out / MESH_FILE, mesh)
    write_geometry_atomic(out / POINTS_FILE, fusion.extract_point_cloud())
    if cfg.preview:
        write_png_atomic(out / PREVIEW_FILE, render_mesh_preview(mesh, trajectory_world_T_cam=poses))
    summary = {
        "source": "ground_truth" if cfg.ground_truth else "predictions",
        "pred_dir": str(cfg.pred_dir),
        "scene": str(cfg.scene),
        "frames_fused": fusion.n_integrated,
        "frames_skipped_tracking_lost": fusion.n_skipped,
        "first_frame": names[0] if names else None,
        "last_frame": names[-1] if names else None,
        "tsdf_backend": fusion.backend,
        "voxel_m": fusion.voxel,
        "sdf_trunc_m": fusion.trunc,
        "max_depth_m": fusion.max_depth,
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "progressive": progressive_files,
    }
    write_json_atomic(out / SUMMARY_FILE, summary)
    if cfg.rerun is not None:
        from videomvs.viz.rerun_log import log_mesh, log_trajectory, open_recording

        with open_recording(cfg.rerun, recording_id=cfg.rerun_recording_id) as rec:
            log_mesh(rec, out / MESH_FILE)
            log_trajectory(rec, poses)
    print(f"fused {fusion.n_integrated} frames of {source} (voxel {fusion.voxel:g} m, trunc {fusion.trunc:g} m, "
          f"max depth {fusion.max_depth:g} m): {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles "
          f"-> {out / MESH_FILE}")
    return 0
