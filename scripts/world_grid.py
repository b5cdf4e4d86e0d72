#!/usr/bin/env python
"""Picture for docs/synthetic.md: frames and depth of several seeds of each synthetic world beside real HoloLens
frames.

    .venv/bin/python scripts/world_grid.py [--seeds 0 1 2 3] [--frames 40 100] [--out docs/images/worlds.jpg]
        [--hololens ../shared/data/hololens-000]

Rows: procedural world, rooms world, HoloLens (real); each cell is an image over its depth (turbo, 0–5 m, black =
no value). Synthetic scenes are rendered at 320×256 and the frames shown are fixed indices of each scene (not
picked by looks); HoloLens frames are evenly spaced over the sequence.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from videomvs.io_utils import write_bytes_atomic
from videomvs.viz.colormap import colorize_depth

W, H = 320, 256  # render size
CELL_W, CELL_H = 200, 160  # size in the picture
DEPTH_RANGE = (0.0, 5.0)


def _cell(image_hw3: np.ndarray, depth_hw: np.ndarray) -> np.ndarray:
    image = cv2.resize(image_hw3, (CELL_W, CELL_H), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(depth_hw.astype(np.float32), (CELL_W, CELL_H), interpolation=cv2.INTER_NEAREST)
    depth_rgb = colorize_depth(depth, *DEPTH_RANGE)
    depth_rgb[depth <= 0] = 0
    return np.concatenate([image, depth_rgb], axis=0)


def _label(row: np.ndarray, text: str) -> np.ndarray:
    band = np.full((28, row.shape[1], 3), 255, np.uint8)
    cv2.putText(band, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, row], axis=0)


def synthetic_row(world: str, seeds: list[int], frames: list[int]) -> np.ndarray:
    from videomvs.synthetic import SyntheticConfig, SyntheticScene

    cells = []
    for seed in seeds:
        scene = SyntheticScene(SyntheticConfig(seed=seed, world=world, n_frames=max(frames) + 1, width=W, height=H))
        for i in frames:
            cells.append(_cell(*scene.render(i)))
    return np.concatenate(cells, axis=1)


def hololens_row(folder: Path, count: int) -> np.ndarray:
    from videomvs.data.scene import load_scene, read_depth_m, read_image_rgb

    scene = load_scene(folder, check_files=False, require_depth=True)
    picks = np.linspace(0, len(scene) - 1, count + 2)[1:-1].round().astype(int)
    cells = []
    for i in picks:
        cells.append(_cell(read_image_rgb(scene.image_paths[i]), read_depth_m(scene.depth_paths[i])))
    return np.concatenate(cells, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--frames", type=int, nargs="+", default=[40, 100], help="frame indices shown per seed")
    parser.add_argument("--out", type=Path, default=Path("docs/images/worlds.jpg"))
    parser.add_argument("--hololens", type=Path, default=Path("../shared/data/hololens-000"))
    args = parser.parse_args()
    which = f"seeds {', '.join(map(str, args.seeds))}, frames {', '.join(map(str, args.frames))} of each"
    rows = [_label(synthetic_row("procedural", args.seeds, args.frames), f"procedural world ({which})"),
            _label(synthetic_row("rooms", args.seeds, args.frames), f"rooms world ({which})")]
    if args.hololens.is_dir():
        count = len(args.seeds) * len(args.frames)
        rows.append(_label(hololens_row(args.hololens, count), "real: HoloLens (hololens-000, evenly spaced)"))
    grid = np.concatenate(rows, axis=0)
    ok, buf = cv2.imencode(args.out.suffix or ".jpg", np.ascontiguousarray(grid[..., ::-1]),
                           [cv2.IMWRITE_JPEG_QUALITY, 88])
    if not ok:
        raise SystemExit(f"could not encode {args.out}")
    write_bytes_atomic(args.out, buf.tobytes())
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]}); depth colour range {DEPTH_RANGE[0]}-{DEPTH_RANGE[1]} m")


if __name__ == "__main__":
    main()
