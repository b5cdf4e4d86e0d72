"""``videomvs fuse PRED_DIR SCENE --out DIR``: TSDF-fuse depth maps into a coloured mesh."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Iterator, Literal

import numpy as np
import tyro

MESH_FILE = "mesh.ply"
POINTS_FILE = "points.ply"
PREVIEW_FILE = "mesh_preview.png"
SUMMARY_FILE = "fuse.json"
PROGRESSIVE_DIR = "progressive"
FUSE_OUTPUTS = (MESH_FILE, POINTS_FILE, PREVIEW_FILE, SUMMARY_FILE, PROGRESSIVE_DIR)
"""Top-level names ``videomvs fuse`` writes into DIR (replaced as a whole by each run)."""


@dataclass
class FuseConfig:
    """TSDF-fuse the predicted depth maps of PRED_DIR (or, with --ground-truth, the scene's own depth) into
    DIR/mesh.ply, DIR/points.ply, a preview DIR/mesh_preview.png and a summary DIR/fuse.json.

    Predictions are fused at network resolution with their own K and poses; the colour is the scene image
    resized to that resolution. With --ground-truth the scene's depth maps of the same frames are fused at
    their own resolution (every frame of the scene, or a --max-frames prefix, if PRED_DIR has no
    predictions.npz: pass any path, e.g. "-").

    Everything is written into a temporary folder beside DIR and swapped in only when the run succeeded; a new run
    replaces the outputs of the previous one as a whole (e.g. DIR/progressive/), other files in DIR are kept. DIR may
    not be the scene, contain it, or lie in its images/ or depth/; one run at a time (lock file .DIR.lock).
    """

    pred_dir: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="PRED_DIR")]]
    """Folder with predictions.npz (names, depth, K, world_T_cam), as written by videomvs predict. With
    --ground-truth and no predictions.npz there (e.g. "-"), every scene frame (or --max-frames) is fused."""
    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE")]]
    """Scene folder (images/, poses.txt, K.txt; depth/ for --ground-truth)."""
    out: Annotated[Path, tyro.conf.arg(metavar="DIR")]
    """Output folder (created; replaced as a whole by each run, see above)."""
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
    overwrite: bool = False
    """Write into a non-empty DIR that no earlier ``videomvs fuse`` wrote (it has no .videomvs-fuse.json): files
    named like fuse's outputs are replaced, other files are kept. Without it such a folder is refused."""
    progress: bool = True
    """Show a progress bar (--no-progress for logs)."""
    resolution: Literal["network", "full"] = "network"
    """Fuse predictions at network resolution with their own K (network), or upsampled (nearest, as predict's
    depth PNGs) to the image size with the scene's K (full; with predict --crop, to the cropped region)."""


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
    from videomvs.outputs import refuse_overlap
    from videomvs.formats.predictions import load_predictions, predictions_path

    refuse_overlap(cfg.out, scene=cfg.scene)
    if not cfg.ground_truth and not predictions_path(cfg.pred_dir).is_file():
        load_predictions(cfg.pred_dir)  # its clear error, before DIR (perhaps inside PRED_DIR) is created
    if cfg.rerun is not None:
        refuse_overlap(cfg.rerun, scene=cfg.scene, flag="--rerun")


def _frames(cfg: FuseConfig) -> tuple[list[str], Iterator[_Frame], np.ndarray, str]:
    """Names, a lazy frame iterator, the poses and a description of the depth source."""
    from videomvs.data.scene import load_scene
    from videomvs.formats.predictions import load_predictions, predictions_path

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
        if cfg.resolution == "full":
            source += " upsampled to the image size"

    def frames() -> Iterator[_Frame]:
        for k, (name, idx) in enumerate(zip(names, indices)):
            image = scene.image(idx)
            if cfg.ground_truth:
                yield _Frame(name, scene.depth(idx), image, scene.K, poses[k])
            else:
                assert preds is not None
                if cfg.resolution == "full":
                    depth, image_c, K = full_resolution(preds.depth[k], image, scene.K, preds.crop_xy)
                    yield _Frame(name, depth, image_c, K, poses[k])
                else:
                    yield _Frame(name, preds.depth[k], image, preds.K, poses[k])

    return names, frames(), poses, source


def full_resolution(depth_hw: np.ndarray, image_rgb: np.ndarray, K_33: np.ndarray,
                    crop_xy: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A network-resolution prediction upsampled (nearest, as predict's depth PNGs) to the image region it covers.

    Args:
        depth_hw: (h, w) predicted depth in metres.
        image_rgb: (H, W, 3) uint8 scene image.
        K_33: (3, 3) intrinsics of the scene image.
        crop_xy: pixels ``predict --crop`` removed on each side ((0, 0) without crop).
    Returns:
        ``(depth, image, K)`` of the covered region: (H', W') depth, (H', W', 3) image, (3, 3) intrinsics with the
        principal point moved by the crop.
    """
    from videomvs.metrics import upsample_nearest

    cx, cy = crop_xy
    h, w = image_rgb.shape[:2]
    region = np.ascontiguousarray(image_rgb[cy:h - cy, cx:w - cx])
    K = np.array(K_33, dtype=np.float64, copy=True)
    K[0, 2] -= cx
    K[1, 2] -= cy
    return upsample_nearest(np.asarray(depth_hw, np.float32), region.shape[:2]), region, K


def run(cfg: FuseConfig) -> int:
    from videomvs.outputs import output_folder, relative_inside

    _check_config(cfg)
    rerun_in_out = None if cfg.rerun is None else relative_inside(cfg.out, cfg.rerun, "--rerun", "mesh.rrd")
    # refused, locked and checked for writing before anything is loaded; written into a temporary folder
    with output_folder(cfg.out, command="fuse", overwrite=cfg.overwrite, outputs=FUSE_OUTPUTS) as tmp:
        message = _fuse_into(cfg, tmp, tmp / rerun_in_out if rerun_in_out is not None else cfg.rerun)
    print(message)
    return 0


def _fuse_into(cfg: FuseConfig, folder: Path, rerun_path: Path | None) -> str:
    """Fuse and write every output into ``folder`` (the temporary folder); returns the summary line."""
    from videomvs.log import progress as progress_bar

    from videomvs.errors import ConfigError
    from videomvs.io_utils import write_json_atomic, write_png_atomic
    from videomvs.recon._open3d import write_geometry_atomic
    from videomvs.recon.render import render_mesh_preview
    from videomvs.recon.tsdf import TSDFFusion

    fusion = TSDFFusion(voxel=cfg.voxel, max_depth=cfg.max_depth, trunc=cfg.trunc)  # checks Open3D first
    names, frames, poses, source = _frames(cfg)
    progressive_files: list[str] = []
    for frame in progress_bar(frames, total=len(names), desc="TSDF fusion", unit="frame", disable=not cfg.progress):
        fused = fusion.integrate(frame.depth_hw, frame.image_rgb, frame.K_33, frame.world_T_cam)
        if fused and cfg.progressive and fusion.n_integrated % cfg.progressive == 0:
            rel = f"{PROGRESSIVE_DIR}/mesh_{fusion.n_integrated:05d}.ply"
            write_geometry_atomic(folder / rel, fusion.extract_mesh())
            progressive_files.append(rel)

    mesh = fusion.extract_mesh()
    if len(mesh.triangles) == 0:
        raise ConfigError(
            f"the fused mesh is empty: {fusion.n_integrated} frames of {source} had no surface within "
            f"--max-depth {cfg.max_depth} m (skipped for lost tracking: {fusion.n_skipped})"
        )
    write_geometry_atomic(folder / MESH_FILE, mesh)
    write_geometry_atomic(folder / POINTS_FILE, fusion.extract_point_cloud())
    if cfg.preview:
        write_png_atomic(folder / PREVIEW_FILE, render_mesh_preview(mesh, trajectory_world_T_cam=poses))
    summary = {
        "source": "ground_truth" if cfg.ground_truth else "predictions",
        "resolution": "image" if cfg.ground_truth or cfg.resolution == "full" else "network",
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
    write_json_atomic(folder / SUMMARY_FILE, summary)
    if rerun_path is not None:
        from videomvs.viz.rerun_log import log_mesh, log_trajectory, open_recording

        with open_recording(rerun_path, recording_id=cfg.rerun_recording_id) as rec:
            log_mesh(rec, folder / MESH_FILE)
            log_trajectory(rec, poses)
    return (f"fused {fusion.n_integrated} frames of {source} (voxel {fusion.voxel:g} m, trunc {fusion.trunc:g} m, "
            f"max depth {fusion.max_depth:g} m): {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles "
            f"-> {cfg.out / MESH_FILE}")
