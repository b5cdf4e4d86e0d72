"""An on-disk cache of rendered synthetic frames (``--data.frame-cache DIR``).

Rendering the 16 frames of a pair batch costs 1–3 s on one core of the AMD EPYC Zen 4 (about 0.06 s a rooms frame in
the v3 world, 0.18 s with every world option), more than the training step itself, and the in-memory LRU cache of
:class:`videomvs.train.data.SyntheticSource` is lost whenever a run stops: a resumed chunk, the fusion stage after
the pair stage and a second run over the same scenes all render the same frames again. With a frame cache each frame
is rendered once and then read back from ``DIR``.

Layout: ``DIR/<world>-seed<seed>-<key>/`` holds ``scene.json`` (the scene's :class:`SyntheticConfig` and the
fingerprint, for people), ``cameras.npz`` (its poses and intrinsics) and one ``NNNNNN.npz`` per frame (``image``
(H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres, compressed). ``key`` hashes the whole configuration and the
renderer's fingerprint (the source code of ``videomvs.synthetic`` and the package version), so a changed world or
renderer never reads stale frames; the Debian asset packages are fixed by the distribution and not hashed. Files are
written atomically; a file that cannot be read back (or has the wrong shape) is rendered again and replaced. Frames
read from the cache are the rendered bytes, so training is bit for bit the same with or without it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from videomvs.io_utils import write_bytes_atomic, write_text_atomic

FORMAT = "videomvs-frame-cache/1"


@functools.lru_cache(maxsize=1)
def renderer_fingerprint() -> str:
    """SHA-256 (hex, 16 characters) of the package version and every source file of ``videomvs.synthetic``."""
    import videomvs
    import videomvs.synthetic as synthetic

    h = hashlib.sha256(f"{FORMAT}\n{getattr(videomvs, '__version__', '?')}\n".encode())
    for path in sorted(Path(synthetic.__file__).parent.glob("*.py")):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def scene_key(config) -> str:  # config: SyntheticConfig
    """The cache folder name of one synthetic scene: ``<world>-seed<seed>-<hash of config and renderer>``."""
    fields = dataclasses.asdict(config)
    text = json.dumps(fields, sort_keys=True, default=str) + "\n" + renderer_fingerprint()
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    return f"{config.world}-seed{config.seed}-{digest}"


class FrameCache:
    """The cached frames of one synthetic scene.

    Args:
        root: the cache folder (``--data.frame-cache``); created on the first write.
        config: the scene's :class:`videomvs.synthetic.SyntheticConfig`.
    """

    def __init__(self, root: str | os.PathLike, config) -> None:
        self.config = config
        self.folder = Path(root) / scene_key(config)
        self.shape = (int(config.height), int(config.width))

    def path(self, i: int) -> Path:
        """The file of frame ``i``."""
        return self.folder / f"{int(i):06d}.npz"

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame ``i`` as (image (H, W, 3) uint8, depth (H, W) float32), or None when it is not (validly) cached."""
        arrays = _read_npz(self.path(i), ("image", "depth"))
        if arrays is None:
            return None
        image, depth = arrays
        if (image.dtype != np.uint8 or image.shape != (*self.shape, 3) or depth.dtype != np.float32
                or depth.shape != self.shape):
            return None
        return np.ascontiguousarray(image), np.ascontiguousarray(depth)

    def load_cameras(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The scene's (N, 4, 4) world_T_cam and (3, 3) K (float64), or None when they are not cached."""
        arrays = _read_npz(self.folder / "cameras.npz", ("world_T_cam", "K_33"))
        if arrays is None:
            return None
        world_T_cam, K_33 = arrays
        n = int(self.config.n_frames)
        if world_T_cam.shape != (n, 4, 4) or K_33.shape != (3, 3) or world_T_cam.dtype != np.float64:
            return None
        return world_T_cam, K_33.astype(np.float64)

    def store_cameras(self, world_T_cam: np.ndarray, K_33: np.ndarray) -> None:
        """Write the scene's poses and intrinsics atomically (``cameras.npz``)."""
        self._write_meta()
        _write_npz(self.folder / "cameras.npz", compressed=False, world_T_cam=np.asarray(world_T_cam, np.float64),
                   K_33=np.asarray(K_33, np.float64))

    def _write_meta(self) -> None:
        if not (self.folder / "scene.json").is_file():
            meta = {"format": FORMAT, "renderer": renderer_fingerprint(),
                    "config": dataclasses.asdict(self.config)}
            write_text_atomic(self.folder / "scene.json", json.dumps(meta, indent=1, default=str) + "\n")

    def store(self, i: int, image: np.ndarray, depth: np.ndarray) -> None:
        """Write frame ``i`` atomically (and the scene's ``scene.json`` on the first write)."""
        self._write_meta()
        _write_npz(self.path(i), compressed=True, image=np.ascontiguousarray(image, dtype=np.uint8),
                   depth=np.ascontiguousarray(depth, dtype=np.float32))


def _read_npz(path: Path, names: tuple[str, ...]) -> tuple[np.ndarray, ...] | None:
    """The named arrays of an ``.npz`` file, or None when it is missing, damaged or lacks one of them."""
    try:
        with np.load(path, allow_pickle=False) as data:
            return tuple(data[name] for name in names)
    except (FileNotFoundError, KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile):
        return None


def _write_npz(path: Path, *, compressed: bool, **arrays: np.ndarray) -> None:
    """Write ``arrays`` as an ``.npz`` file atomically."""
    buffer = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    write_bytes_atomic(path, buffer.getvalue())
