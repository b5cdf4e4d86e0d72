"""``videomvs reconstruct SRC --out DIR``: from a capture (or a scene) to a mesh in one command.

The stages are the commands' own run functions, configured by nested options: ``--conversion.*`` (with
``--format``: :func:`videomvs.convert.convert`), ``--predict.*`` (``videomvs predict``, its defaults: bundled
weights, its dtype), ``--fuse.*`` (``videomvs fuse``, here at full resolution by default) and ``--video.*``
(``videomvs video``). Everything is written into one temporary folder beside DIR and swapped in when every stage
succeeded (``videomvs.outputs.output_folder``: one run at a time, ``--overwrite`` for a folder it did not write).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import io
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from videomvs.commands.fuse import FuseConfig
from videomvs.commands.predict import PredictConfig
from videomvs.commands.video import VideoConfig
from videomvs.convert.common import ConvertOptions

CaptureFormat = Literal["3dscannerapp", "strayscanner", "record3d", "arkitscenes", "video", "nerfstudio", "colmap",
                        "scannet", "7scenes", "tum", "iclnuim", "rgbdscenes"]
OUTPUTS = ("scene", "prediction", "mesh", "video.mp4", "recording.rrd", "mesh.rrd", "capture_checks.txt")
"""Top-level names ``videomvs reconstruct`` writes into DIR (replaced as a whole by each run)."""


@dataclass
class PredictStage(PredictConfig):
    """``videomvs predict``'s options (the scene and the output folder are reconstruct's)."""

    scene: tyro.conf.Suppress[Path] = Path("-")
    out: tyro.conf.Suppress[Path] = Path("-")
    rerun: tyro.conf.Suppress[Path | None] = None
    overwrite: tyro.conf.Suppress[bool] = False


@dataclass
class FuseStage(FuseConfig):
    """``videomvs fuse``'s options (inputs and output folder are reconstruct's); full resolution by default."""

    pred_dir: tyro.conf.Suppress[Path] = Path("-")
    scene: tyro.conf.Suppress[Path] = Path("-")
    out: tyro.conf.Suppress[Path] = Path("-")
    rerun: tyro.conf.Suppress[Path | None] = None
    overwrite: tyro.conf.Suppress[bool] = False
    ground_truth: tyro.conf.Suppress[bool] = False
    resolution: Literal["network", "full"] = "full"
    """Fuse the predictions upsampled to the image size with the scene's K (full) or at network resolution."""


@dataclass
class VideoStage(VideoConfig):
    """``videomvs video``'s options (inputs and file are reconstruct's)."""

    pred_dir: tyro.conf.Suppress[Path] = Path("-")
    scene: tyro.conf.Suppress[Path] = Path("-")
    out: tyro.conf.Suppress[Path | None] = None
    overwrite: tyro.conf.Suppress[bool] = False


@dataclass
class ReconstructConfig:
    """From a capture to a mesh: convert (with --format), check the capture, predict depth, TSDF-fuse a mesh, write
    its preview, a video and (with rerun-sdk) rerun recordings, and print where each is.

    DIR gets scene/ (the converted scene, with --format), prediction/ (videomvs predict's outputs), mesh/
    (mesh.ply, points.ply, mesh_preview.png, fuse.json), video.mp4, recording.rrd and mesh.rrd, and
    capture_checks.txt. Everything is written into a temporary folder beside DIR and swapped in only when every
    stage succeeded; a failed or interrupted run leaves DIR as it was. DIR may not be SRC or contain it; a
    non-empty DIR that reconstruct did not write needs --overwrite; one run at a time (lock file .DIR.lock).
    """

    src: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SRC")]]
    """A scene folder (images/, poses.txt, K.txt), or with --format a capture (app export, .r3d, video, ...)."""
    out: Path
    """Output folder (created; replaced as a whole by each run, see above)."""
    format: CaptureFormat | None = None
    """Convert SRC from this format first (videomvs convert FORMAT; docs/captures.md). Default: SRC is a scene."""
    conversion: ConvertOptions = field(default_factory=ConvertOptions)
    """videomvs convert's options (--conversion.size, --conversion.min-confidence, --conversion.poses, ...)."""
    predict: PredictStage = field(default_factory=PredictStage)
    """videomvs predict's options (--predict.weights, --predict.size, --predict.crop, ...)."""
    fuse: FuseStage = field(default_factory=FuseStage)
    """videomvs fuse's options (--fuse.voxel, --fuse.max-depth, ...)."""
    video: VideoStage = field(default_factory=VideoStage)
    """videomvs video's options (--video.fps, ...)."""
    make_video: bool = True
    """Write video.mp4 (needs imageio-ffmpeg)."""
    rerun: bool = True
    """Write recording.rrd and mesh.rrd when rerun-sdk is installed."""
    check: bool = True
    """Run the capture checks (printed and written to capture_checks.txt)."""
    overwrite: bool = False
    """Write into a non-empty DIR that no earlier ``videomvs reconstruct`` wrote (its files named like the outputs
    are replaced, others kept)."""


class _FinalPaths(io.TextIOBase):
    """A stdout wrapper that prints the temporary folder's path as the final one (the stages name their outputs)."""

    def __init__(self, stream: io.TextIOBase, tmp: Path, final: Path) -> None:
        self.stream, self.tmp, self.final = stream, str(tmp), str(final)

    def write(self, text: str) -> int:
        self.stream.write(text.replace(self.tmp, self.final))
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def run(cfg: ReconstructConfig) -> int:
    """Run every stage into a temporary folder beside ``cfg.out`` and swap it in; returns the exit status."""
    import contextlib

    from videomvs.outputs import absolute, output_folder, refuse_overlap
    from videomvs.recon._open3d import require_open3d

    if cfg.format is None and cfg.conversion != ConvertOptions():
        from videomvs.errors import ConfigError

        raise ConfigError("--conversion.* options need --format FORMAT (without it SRC is a scene, not converted)")
    refuse_overlap(cfg.out, scene=None if cfg.format else cfg.src,
                   inputs=[cfg.src, cfg.conversion.poses, cfg.conversion.intrinsics_file])
    require_open3d()  # the mesh is the point: fail before converting and predicting
    out = absolute(cfg.out)
    with output_folder(cfg.out, command="reconstruct", overwrite=cfg.overwrite, outputs=OUTPUTS) as tmp:
        with contextlib.redirect_stdout(_FinalPaths(sys.stdout, tmp, out)):
            written = _stages(cfg, tmp)
    print("\nwrote:")
    for rel, what in written:
        print(f"  {out / rel}   {what}")
    if any(rel.endswith(".rrd") for rel, _ in written):
        print(f"view in 3-D: rerun {out / 'recording.rrd'} {out / 'mesh.rrd'}")
    return 0


def _stages(cfg: ReconstructConfig, tmp: Path) -> list[tuple[str, str]]:
    """Convert, check, predict, fuse, video into ``tmp``; returns ``(relative path, description)`` of the outputs."""
    from videomvs.commands import fuse, predict, video

    rerun = cfg.rerun and importlib.util.find_spec("rerun") is not None
    make_video = cfg.make_video and importlib.util.find_spec("imageio_ffmpeg") is not None
    n_stages = 2 + bool(cfg.format) + make_video
    stage = iter(range(1, n_stages + 1))
    written: list[tuple[str, str]] = []
    scene_dir = cfg.src
    if cfg.format:
        print(f"[{next(stage)}/{n_stages}] convert {cfg.format}: {cfg.src}")
        scene_dir = _convert(cfg, tmp / "scene")
        written.append(("scene", "the converted scene (images/, depth/, poses.txt, K.txt)"))
    if cfg.check:
        _check(cfg, scene_dir, tmp / "capture_checks.txt")
        written.append(("capture_checks.txt", "why results may be poor, with what to do"))
    recording_id = f"videomvs-reconstruct-{Path(cfg.src).stem}"
    print(f"[{next(stage)}/{n_stages}] predict")
    predict.run(dataclasses.replace(cfg.predict, scene=scene_dir, out=tmp / "prediction",
                                    rerun=tmp / "recording.rrd" if rerun else None, rerun_recording_id=recording_id))
    written.append(("prediction", "depth maps (depth/, preview/), predictions.npz, keyframes.txt"))
    print(f"[{next(stage)}/{n_stages}] fuse")
    fuse.run(dataclasses.replace(cfg.fuse, pred_dir=tmp / "prediction", scene=scene_dir, out=tmp / "mesh",
                                 rerun=tmp / "mesh.rrd" if rerun else None, rerun_recording_id=recording_id))
    written += [("mesh/mesh.ply", "the mesh"), ("mesh/mesh_preview.png", "its preview")]
    if make_video:
        print(f"[{next(stage)}/{n_stages}] video")
        video.run(dataclasses.replace(cfg.video, pred_dir=tmp / "prediction", scene=scene_dir,
                                      out=tmp / "video.mp4"))
        written.append(("video.mp4", "input | depth | ground truth | error, per keyframe"))
    elif cfg.make_video:
        print("note: no video.mp4 (install imageio-ffmpeg: pip install \"videomvs[viz]\")")
    if rerun:
        written += [("recording.rrd", "rerun: trajectory, images, depth"), ("mesh.rrd", "rerun: the mesh")]
    elif cfg.rerun:
        print("note: no rerun recordings (install rerun-sdk: pip install \"videomvs[rerun]\")")
    return written


def _convert(cfg: ReconstructConfig, out: Path) -> Path:
    """Convert SRC into ``out`` with the library converter; the one scene's folder."""
    from videomvs.convert import convert
    from videomvs.errors import ConfigError

    results = convert(cfg.format, cfg.src, out, cfg.conversion, log=print)
    if len(results) != 1:
        raise ConfigError(f"{cfg.src} holds {len(results)} scenes ({', '.join(r.name for r in results[:4])}); "
                          "reconstruct takes one: pass a single scene's folder")
    return results[0].path


def _check(cfg: ReconstructConfig, scene_dir: Path, report: Path) -> None:
    """Print the capture checks of the scene and write them to ``report``."""
    from videomvs.capture_checks import check_scene, format_checks
    from videomvs.data.scene import load_scene
    from videomvs.io_utils import write_text_atomic
    from videomvs.weights import resolve_weights

    _, _, meta = resolve_weights(cfg.predict.weights, cfg.predict.network)
    scene = load_scene(scene_dir, check_files=False)
    text = format_checks(check_scene(scene, meta, n_measurement=cfg.predict.measurement_frames,
                                     fuse_max_depth=cfg.fuse.max_depth))
    print(text)
    write_text_atomic(report, text + "\n")
