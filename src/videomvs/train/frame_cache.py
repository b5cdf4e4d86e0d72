"""An on-disk cache of rendered synthetic frames (``--data.frame-cache DIR``).

Rendering a rooms frame costs 0.2–0.7 s on one core, more than a training step of the ``small`` networks, and the
in-memory LRU cache of :class:`videomvs.train.data.SyntheticSource` is lost whenever a run stops: a resumed chunk,
the fusion stage after the pair stage and a second run over the same scenes all render the same frames again.
With a frame cache each frame is rendered once and then read back from ``DIR``.

Layout: ``DIR/<world>-seed<seed>-<key>/`` holds ``scene.json`` (the scene's :class:`SyntheticConfig` and the
fingerprint, for people), ``cameras.npz`` (its poses and intrinsics) and one ``NNNNNN.npz`` per frame (``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32
metres, compressed). ``key`` hashes the whole configuration and the renderer's fingerprint (the source code of
``videomvs.synthetic`` and the package version), so a changed world or renderer never reads stale frames; the
Debian asset packages are fixed by the distribution and not hashed. Files are written atomically; a file that
cannot be read back (or has the wrong shape) is rendered again and replaced. Frames read from the cache are the
rendered bytes, so training is bit for bit the same with or without it.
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

from videomvs.io_utils import atomic_path, write_text_atomic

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
        path = self.path(i)
        try:
            with np.load(path, allow_pickle=False) as data:
                image, depth = data["image"], data["depth"]
        except (FileNotFoundError, KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile):
            return None
        if (image.dtype != np.uint8 or image.shape != (*self.shape, 3) or depth.dtype != np.float32
                or depth.shape != self.shape):
            return None
        return np.ascontiguousarray(image), np.ascontiguousarray(depth)

    def load_cameras(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The scene's (N, 4, 4) world_T_cam and (3, 3) K (float64), or None when they are not cached."""
        try:
            with np.load(self.folder / "cameras.npz", allow_pickle=False) as data:
                world_T_cam, K_33 = data["world_T_cam"], data["K_33"]
        except (FileNotFoundError, KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile):
            return None
        n = int(self.config.n_frames)
        if world_T_cam.shape != (n, 4, 4) or K_33.shape != (3, 3) or world_T_cam.dtype != np.float64:
            return None
        return world_T_cam, K_33.astype(np.float64)

    def store_cameras(self, world_T_cam: np.ndarray, K_33: np.ndarray) -> None:
        """Write the scene's poses and intrinsics atomically (``cameras.npz``)."""
        self._write_meta()
        buffer = io.BytesIO()
        np.savez(buffer, world_T_cam=np.asarray(world_T_cam, np.float64), K_33=np.asarray(K_33, np.float64))
        with atomic_path(self.folder / "cameras.npz") as tmp:
            tmp.write_bytes(buffer.getvalue())

    def _write_meta(self) -> None:
        if not (self.folder / "scene.json").is_file():
            meta = {"format": FORMAT, "renderer": renderer_fingerprint(),
                    "config": dataclasses.asdict(self.config)}
            write_text_atomic(self.folder / "scene.json", json.dumps(meta, indent=1, default=str) + "\n")

    def store(self, i: int, image: np.ndarray, depth: np.ndarray) -> None:
        """Write frame ``i`` atomically (and the scene's ``scene.json`` on the first write)."""
        self._write_meta()
        buffer = io.BytesIO()
        np.savez_compressed(buffer, image=np.ascontiguousarray(image, dtype=np.uint8),
                            depth=np.ascontiguousarray(depth, dtype=np.float32))
        with atomic_path(self.path(i)) as tmp:
            tmp.write_bytes(buffer.getvalue())
