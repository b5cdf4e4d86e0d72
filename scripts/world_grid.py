#!/usr/bin/env python
"""Picture for docs/synthetic.md: frames and depth of several seeds of each synthetic world beside real HoloLens
frames.

    .venv/bin/python scripts/world_grid.py [--seeds 0 1 2 3] [--out docs/images/worlds.png]
        [--hololens ../shared/data/hololens-000]

Rows: procedural world, rooms world, HoloLens (real); each cell is an image over its depth (turbo, 0–5 m).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from videomvs.io_utils import write_png_atomic
from videomvs.viz.colormap import colorize_depth

W, H = 320, 256
DEPTH_RANGE = (0.0, 5.0)


def _cell(image_hw3: np.ndarray, depth_hw: np.ndarray) -> np.ndarray:
    image = cv2.resize(image_hw3, (W, H), interpolation=cv2.INTER_AREA)
    depth = cv2.resize(depth_hw.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
    depth_rgb = colorize_depth(depth, *DEPTH_RANGE)
    depth_rgb[depth <= 0] = 0
    return np.concatenate([image, depth_rgb], axis=0)


def _label(row: np.ndarray, text: str) -> np.ndarray:
    band = np.full((28, row.shape[1], 3), 255, np.uint8)
    cv2.putText(band, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, row], axis=0)


def synthetic_row(world: str, seeds: list[int]) -> np.ndarray:
    from videomvs.synthetic import SyntheticConfig, SyntheticScene

    cells = []
    for seed in seeds:
        scene = SyntheticScene(SyntheticConfig(seed=seed, world=world, n_frames=120, width=W, height=H))
        image, depth = scene.render(60)
        cells.append(_cell(image, depth))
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
    parser.add_argument("--out", type=Path, default=Path("docs/images/worlds.png"))
    parser.add_argument("--hololens", type=Path, default=Path("../shared/data/hololens-000"))
    args = parser.parse_args()
    rows = [_label(synthetic_row("procedural", args.seeds), "procedural world (seeds " +
                   ", ".join(map(str, args.seeds)) + ")"),
            _label(synthetic_row("rooms", args.seeds), "rooms world (same seeds)")]
    if args.hololens.is_dir():
        rows.append(_label(hololens_row(args.hololens, len(args.seeds)), "real: HoloLens (hololens-000)"))
    grid = np.concatenate(rows, axis=0)
    write_png_atomic(args.out, grid)
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]}); depth colour range {DEPTH_RANGE[0]}-{DEPTH_RANGE[1]} m")


if __name__ == "__main__":
    main()
