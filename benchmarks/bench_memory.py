"""Memory of ``videomvs predict`` over a long scan (not a test: it prints measurements).

    .venv/bin/python benchmarks/bench_memory.py [--keyframes 10000] [--size 160x128] [--every 500]
        [--network pair|fusion] [--weights FILE] [--threads 1] [--baseline] [--out DIR]

Runs the predict pipeline exactly as the command does — :func:`videomvs.online.predict_scene` feeding
:class:`videomvs.commands.predict.PredictionWriter` (depth and preview PNGs, the raw depth file, per-frame metrics)
inside :func:`videomvs.outputs.output_folder`, then ``predictions.npz`` assembled from the raw file — on a synthetic
in-memory stream of posed RGB-D frames where every frame is a keyframe (0.12 m between frames). The network is a
tiny randomly initialised one (``--weights`` for a real one; the depth values do not matter for memory). Prints
the resident set size (RSS, from /proc) every ``--every`` keyframes, the peak (``getrusage``), and the RSS growth per
keyframe fitted over the second half of the run: flat means ≈ 0 kB per keyframe.

``--baseline`` also keeps every prediction and its ground truth in lists, as the command did before issue 15
(all depth maps and ground truths held until the end), to show the growth that streaming removes.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


sys.path.insert(0, str(Path(__file__).resolve().parent))
from _stream import rss_mb as rss_mib  # noqa: E402  (one RSS reader for the benchmarks)


class StreamScene:
    """A duck-typed :class:`videomvs.data.scene.Scene` of ``n`` synthetic frames generated on demand.

    The camera moves 0.12 m per frame back and forth along x over 6 m, looking at a wall 2–3 m away; images are a
    fixed random texture shifted with the camera, depth is the wall's (a ramp), so nothing is stored per frame.
    """

    def __init__(self, n: int, width: int, height: int) -> None:
        self.n = n
        self.image_size = (width, height)
        self.names = [f"{i:06d}.png" for i in range(n)]
        self._index = {name: i for i, name in enumerate(self.names)}
        self.K = np.array([[0.8 * width, 0, (width - 1) / 2], [0, 0.8 * width, (height - 1) / 2], [0, 0, 1.0]])
        x = 0.12 * np.arange(n) % 12.0
        x = np.where(x > 6.0, 12.0 - x, x)  # back and forth: bounded poses
        self.world_T_cam = np.tile(np.eye(4), (n, 1, 1))
        self.world_T_cam[:, 0, 3] = x
        self.has_depth = True
        rng = np.random.default_rng(0)
        self._texture = rng.integers(0, 256, size=(height, width * 4, 3), dtype=np.uint8)
        self._depth = (2.0 + np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :]
                       + np.zeros((height, 1), np.float32))

    def __len__(self) -> int:
        return self.n

    def index_of(self, name: str) -> int:
        return self._index[name]

    def image(self, i: int) -> np.ndarray:
        w = self.image_size[0]
        shift = int(round(self.world_T_cam[i, 0, 3] / 6.0 * 3 * w))
        return np.ascontiguousarray(self._texture[:, shift:shift + w])

    def depth(self, i: int) -> np.ndarray:
        return self._depth.copy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--keyframes", type=int, default=10_000, help="keyframes to predict (frames = keyframes + 1)")
    ap.add_argument("--size", default="160x128", help="image and network size WIDTHxHEIGHT (multiples of 32)")
    ap.add_argument("--every", type=int, default=500, help="print RSS every N keyframes")
    ap.add_argument("--network", choices=["pair", "fusion"], default="pair")
    ap.add_argument("--weights", type=Path, default=None, help="a weights file instead of a tiny random network")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--baseline", action="store_true", help="also hold every depth map and ground truth (old way)")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one, removed)")
    args = ap.parse_args()

    from videomvs.commands.predict import PredictionWriter
    from videomvs.online import OnlineDepthPredictor, predict_scene
    from videomvs.outputs import output_folder

    torch.set_num_threads(args.threads)
    width, height = (int(v) for v in args.size.lower().split("x"))
    if args.weights is not None:
        from videomvs.weights import load_weights

        model = load_weights(args.weights)
    else:
        from videomvs.models import build_network

        torch.manual_seed(0)
        model = build_network(args.network, hyper_channels=4, n_planes=8)
    scene = StreamScene(args.keyframes + 1, width, height)
    predictor = OnlineDepthPredictor(model, scene.K, scene.image_size, network_size=(width, height))
    print(f"{args.keyframes} keyframes at {width}x{height}, {args.network}net "
          f"({'weights ' + str(args.weights) if args.weights else 'tiny random weights'}), "
          f"{args.threads} thread(s){', baseline: holding all maps' if args.baseline else ''}")
    print(f"{'keyframes':>9}  {'RSS MiB':>8}  {'peak MiB':>8}  {'s':>7}")

    held: list = []
    samples: list[tuple[int, float]] = []
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as scratch:
        out = args.out or Path(scratch) / "out"
        t0 = time.perf_counter()
        with output_folder(out, command="predict", overwrite=True) as tmp:
            writer = PredictionWriter(tmp, scene, predictor, n_measurement=2)
            for pred in predict_scene(predictor, scene, progress=False):
                writer.add(pred)
                if args.baseline:
                    held.append((pred, scene.depth(pred.index)))
                k = writer.count
                if k == 1 or k % args.every == 0:
                    rss = rss_mib()
                    samples.append((k, rss))
                    print(f"{k:>9}  {rss:>8.1f}  {peak_mib():>8.1f}  {time.perf_counter() - t0:>7.1f}", flush=True)
            t1 = time.perf_counter()
            metrics = writer.finish()
        print(f"finish (predictions.npz from the raw file, metrics.json): RSS {rss_mib():.1f} MiB, "
              f"peak {peak_mib():.1f} MiB, {time.perf_counter() - t1:.1f} s")
        npz = out / "predictions.npz"
        print(f"predictions.npz {npz.stat().st_size / 2**20:.1f} MiB, {len(list((out / 'depth').iterdir()))} depth "
              f"PNGs, {metrics['n_frames'] if metrics else 0} frames scored, {writer.count / (t1 - t0):.1f} "
              "keyframes/s")
    half = [s for s in samples if s[0] >= samples[-1][0] / 2]
    if len(half) >= 2:
        k, r = np.array(half, dtype=np.float64).T
        slope_kib = float(np.polyfit(k, r, 1)[0]) * 1024
        print(f"RSS growth over the second half: {slope_kib:.2f} KiB per keyframe "
              f"(≈ {slope_kib * 10_000 / 1024:.0f} MiB per 10,000 keyframes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
