"""``videomvs demo``: the whole system on the embedded default — a generated synthetic scene and the bundled weights.

Generates (or reuses from the cache) a synthetic posed RGB-D scene, predicts its keyframes online with the bundled
fusion model, and writes depth maps, previews, strip pictures (input | prediction | ground truth | error), metrics,
an mp4, the TSDF mesh of the predictions and of the ground truth with mesh metrics, and a rerun recording.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from videomvs.errors import ConfigError
from videomvs.synthetic.world_registry import WORLDS

#: ``--world``: ``auto`` or a synthetic world (:data:`videomvs.synthetic.world_registry.WORLDS`).
DemoWorld = Literal[("auto", *WORLDS)]  # type: ignore[valid-type]


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/videomvs`` (default ``~/.cache/videomvs``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "videomvs"


@dataclass
class DemoConfig:
    """Run the demo on a generated synthetic scene and the bundled default weights."""

    out: Path = Path("demo-output")
    """Output folder."""
    seed: int = 7
    """Seed of the synthetic scene."""
    world: DemoWorld = "auto"
    """Synthetic world: auto = the furnished rooms world when its assets (Debian packages) are installed, else the
    procedural world."""
    frames: int = 150
    """Frames of the synthetic scene (30 fps)."""
    size: str = "320x256"
    """Synthetic image size WIDTHxHEIGHT."""
    network_size: str | None = None
    """Network input WIDTHxHEIGHT (default: the size recommended by the weights, else 320x256)."""
    network: Literal["fusion", "pair"] = "fusion"
    """Network to run."""
    weights: Path | None = None
    """Weights file (default: the bundled weights of --network)."""
    dtype: Literal["auto", "float32", "float32-exact", "float64", "bfloat16"] = "auto"
    """Network precision, as ``videomvs predict --dtype`` (auto: bfloat16 on CPUs with native bf16, float32
    elsewhere; printed and stored in prediction/config.json)."""
    cache_dir: Path | None = None
    """Where generated scenes are cached (default: $XDG_CACHE_HOME/videomvs)."""
    strips: int = 4
    """Keyframes shown in strip.png."""
    reconstruction: bool = True
    """Also TSDF-fuse meshes (needs the recon extra, Open3D) and compute mesh metrics against the ground truth."""
    video: bool = True
    """Also write video.mp4 (needs imageio-ffmpeg)."""
    rerun: bool = True
    """Also write rerun recordings (recording.rrd, mesh.rrd; needs rerun-sdk)."""
    threads: int | None = None
    """CPU threads for torch."""
    progress: bool = True
    """Show progress bars."""
    overwrite: bool = False
    """Let predict, video and fuse replace outputs under --out that they did not write (e.g. a demo folder made by an
    older version); without it such files are refused."""


def demo_world(world: str) -> str:
    """The world the demo uses: ``auto`` → rooms when its assets are installed (else procedural, said once)."""
    if world != "auto":
        return world
    from videomvs.synthetic.assets import AssetsMissing

    try:
        WORLDS["rooms"].check_available()
    except AssetsMissing as exc:
        print(f"world: procedural (the rooms world needs its assets: {str(exc).splitlines()[0]})")
        return "procedural"
    return "rooms"


def ensure_scene(cfg: DemoConfig) -> Path:
    """The cached synthetic scene for ``cfg`` (generated once)."""
    from videomvs.config_utils import parse_network_size
    from videomvs.synthetic import SyntheticConfig, write_scene

    width, height = parse_network_size(cfg.size)
    synth = SyntheticConfig(seed=cfg.seed, world=demo_world(cfg.world), n_frames=cfg.frames, width=width,
                            height=height)
    key = hashlib.sha256(json.dumps(asdict(synth), sort_keys=True).encode()).hexdigest()[:12]
    cache = cfg.cache_dir or default_cache_dir()
    scene = cache / f"synthetic-{synth.world}-seed{cfg.seed}-{cfg.frames}f-{width}x{height}-{key}"
    if (scene / "poses.txt").is_file():
        print(f"scene: {scene} (cached)")
        return scene
    print(f"scene: generating {scene}")
    cache.mkdir(parents=True, exist_ok=True)
    write_scene(synth, scene, progress=cfg.progress)
    return scene


def run(cfg: DemoConfig) -> int:
    import numpy as np

    from videomvs.commands.predict import PredictConfig, resolve_weights
    from videomvs.commands.predict import run as run_predict
    from videomvs.data.scene import load_scene
    from videomvs.formats.predictions import predictions_path
    from videomvs.io_utils import write_json_atomic, write_png_atomic
    from videomvs.viz.colormap import strip_image

    if cfg.strips < 0:
        raise ConfigError("--strips must be ≥ 0")
    resolve_weights(cfg.weights, cfg.network)  # fail early, before generating anything
    out = cfg.out
    scene_dir = ensure_scene(cfg)
    recording_id = f"videomvs-demo-{scene_dir.name}"
    pred_dir = out / "prediction"
    run_predict(PredictConfig(
        scene=scene_dir, out=pred_dir, weights=cfg.weights, network=cfg.network, size=cfg.network_size,
        dtype=cfg.dtype, threads=cfg.threads,
        rerun=(out / "recording.rrd") if cfg.rerun else None, rerun_recording_id=recording_id, progress=cfg.progress,
        overwrite=cfg.overwrite,
    ))
    written = [predictions_path(pred_dir), pred_dir / "depth", pred_dir / "preview", pred_dir / "metrics.json"]
    if cfg.rerun:
        written.append(out / "recording.rrd")

    # strips of a few keyframes, spread over the sequence, stacked into one picture
    scene = load_scene(scene_dir, check_files=False)
    with np.load(predictions_path(pred_dir)) as data:
        names = [str(n) for n in data["names"]]
        depth = data["depth"]
    if not names:
        print("no keyframes were predicted; nothing more to show")
        return 0
    picks = sorted(set(np.linspace(0, len(names) - 1, min(cfg.strips, len(names))).round().astype(int).tolist()))
    strips = []
    for p in picks:
        i = scene.index_of(names[p])
        strip = strip_image(scene.image(i), depth[p], scene.depth(i), depth_range=(0.0, 6.0), error_max=0.5,
                            title=f"keyframe {names[p]}")
        write_png_atomic(out / "strips" / f"strip_{Path(names[p]).stem}.png", strip)
        strips.append(strip)
    if strips:
        write_png_atomic(out / "strip.png", np.concatenate(strips, axis=0))
        written += [out / "strip.png", out / "strips"]

    if cfg.video:
        from videomvs.commands.video import VideoConfig
        from videomvs.commands.video import run as run_video

        run_video(VideoConfig(pred_dir=pred_dir, scene=scene_dir, out=out / "video.mp4", depth_max=6.0,
                              overwrite=cfg.overwrite, progress=cfg.progress))
        written.append(out / "video.mp4")

    if cfg.reconstruction:
        from videomvs.commands.fuse import FuseConfig
        from videomvs.commands.fuse import run as run_fuse
        from videomvs.recon.mesh_metrics import evaluate_mesh_files, format_metrics_table

        run_fuse(FuseConfig(pred_dir=pred_dir, scene=scene_dir, out=out / "mesh", max_depth=6.0,
                            rerun=(out / "mesh.rrd") if cfg.rerun else None, rerun_recording_id=recording_id,
                            overwrite=cfg.overwrite, progress=cfg.progress))
        run_fuse(FuseConfig(pred_dir=pred_dir, scene=scene_dir, out=out / "mesh_gt", max_depth=6.0,
                            ground_truth=True, preview=True, overwrite=cfg.overwrite, progress=cfg.progress))
        metrics = evaluate_mesh_files(out / "mesh" / "mesh.ply", out / "mesh_gt" / "mesh.ply")
        write_json_atomic(out / "mesh_metrics.json", metrics.as_dict())
        print("mesh metrics of the predicted mesh against the ground-truth fusion (same frames):")
        print(format_metrics_table(metrics))
        written += [out / "mesh" / "mesh.ply", out / "mesh" / "mesh_preview.png", out / "mesh_gt" / "mesh.ply",
                    out / "mesh_metrics.json"]
        if cfg.rerun:
            written.append(out / "mesh.rrd")

    print("\nwrote:")
    for path in written:
        print(f"  {path}")
    if cfg.rerun:
        print(f"view the 3-D recording with: rerun {out / 'recording.rrd'} {out / 'mesh.rrd' if cfg.reconstruction else ''}")
    return 0
