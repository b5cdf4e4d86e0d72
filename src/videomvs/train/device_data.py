"""Training batches rendered and augmented on the training device (the GPU), with no DataLoader.

:class:`DeviceSyntheticBatches` keeps a set of synthetic scenes (``videomvs.synthetic``) whose renderers live on the
training device, renders the frames that a batch needs there (caching them in device memory), and applies the same
augmentations as :class:`videomvs.train.data.TrainingDataset` with torch ops: random reversal, the geometric scale
augmentation (depth and pose translations, narrowed to the plane range) and the colour jitter (gamma, contrast,
brightness in random order, skipped for very dark or bright samples). Frames are rendered at the network size, so
nothing is cropped or resized. Batches have the layout the training objectives take (``images`` (B, L, 3, H, W)
ImageNet-normalised, ``depths`` (B, L, 1, H, W) metres, ``world_T_cam`` (B, L, 4, 4), ``K`` (B, 3, 3)).

Everything random is drawn from ``numpy.random.default_rng([seed, batch_index])``, so batch ``k`` is the same on
every run with the same scenes. See ``docs/conventions.md`` for the frames and units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from videomvs.data.preprocess import IMAGENET_MEAN_RGB, IMAGENET_STD_RGB
from videomvs.train.data import COLOR_JITTER_GREY_RANGE, Augmentation, crawl_pairs, crawl_subsequences, draw_scale


class DeviceSyntheticBatches:
    """Endless augmented batches of pairs (``length == 2``) or subsequences from synthetic scenes on ``device``.

    Args:
        configs: one :class:`videomvs.synthetic.SyntheticConfig` per scene; all must render at the same size,
            which is the network input size.
        length: frames per sample (2: pairs as :func:`~videomvs.train.data.crawl_pairs`; more: subsequences as
            :func:`~videomvs.train.data.crawl_subsequences`).
        device: where scenes render and batches live.
        augmentation: the augmentations (None: none).
        plane_range: (min_depth, max_depth) of the network's planes, for the scale narrowing.
        seed: seed of the sample order and every augmentation.
        cache_frames: rendered frames kept on the device per scene (0: render every time).
        progress: show a progress bar while the scenes are built.
        share_with: another instance over the same ``configs`` whose scenes and frame cache this one uses
            (e.g. pairs and subsequences of one set of scenes) instead of building its own.
    Raises:
        ValueError: no scene, mixed render sizes, or no sample in any scene.
    """

    def __init__(self, configs: Sequence, length: int, device: str | torch.device, *,
                 augmentation: Augmentation | None = Augmentation(), plane_range: tuple[float, float] = (0.25, 20.0),
                 seed: int = 0, cache_frames: int = 100_000, progress: bool = False,
                 share_with: DeviceSyntheticBatches | None = None) -> None:
        from videomvs.log import progress as progress_bar

        from videomvs.synthetic import SyntheticScene

        if not configs:
            raise ValueError("at least one synthetic scene is needed")
        sizes = {(int(c.width), int(c.height)) for c in configs}
        if len(sizes) != 1:
            raise ValueError(f"all scenes must render at one size, got {sorted(sizes)}")
        self.image_size = sizes.pop()
        self.length = int(length)
        self.device = torch.device(device)
        self.augmentation = augmentation
        self.plane_range = (float(plane_range[0]), float(plane_range[1]))
        self.seed = int(seed)
        self.cache_frames = int(cache_frames)
        if share_with is not None:
            if [s.config for s in share_with.scenes] != list(configs) or share_with.device != self.device:
                raise ValueError("share_with must hold the same scene configurations on the same device")
            self.scenes = share_with.scenes
        else:
            self.scenes = [SyntheticScene(c, device=self.device, cpu_threads=None)
                           for c in progress_bar(configs, desc="building scenes", unit="scene",
                                                 disable=not progress, leave=False)]
        self.samples: list[tuple[int, tuple[int, ...]]] = []
        for s, scene in enumerate(self.scenes):
            poses = np.asarray(scene.world_T_cam, dtype=np.float64)
            found = crawl_pairs(poses) if self.length == 2 else crawl_subsequences(poses, self.length)
            self.samples += [(s, tuple(int(i) for i in idx)) for idx in found]
        if not self.samples:
            raise ValueError(f"no training samples of {self.length} frames in {len(configs)} scene(s)")
        self._cache: list[dict[int, tuple[torch.Tensor, torch.Tensor]]] = (
            share_with._cache if share_with is not None else [{} for _ in self.scenes])
        self._mean = torch.tensor(IMAGENET_MEAN_RGB, dtype=torch.float32, device=self.device).view(3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD_RGB, dtype=torch.float32, device=self.device).view(3, 1, 1)

    def __len__(self) -> int:
        return len(self.samples)

    def frame(self, scene: int, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W, 3) float32 RGB in [0, 1] and (H, W) float32 depth in metres (0 = no value), on the device."""
        cache = self._cache[scene]
        if i in cache:
            return cache[i]
        image, depth = self.scenes[scene].render_torch(i)
        out = (image.float() / 255.0, torch.nan_to_num(depth.float(), nan=0.0, posinf=0.0, neginf=0.0))
        if len(cache) < self.cache_frames:
            cache[i] = out
        return out

    def _jitter(self, images_lhw3: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        gamma, contrast, brightness = rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2), rng.uniform(-0.03, 0.03)
        order = rng.permutation(3)
        grey = float(images_lhw3.mean()) * 255.0
        if not COLOR_JITTER_GREY_RANGE[0] < grey < COLOR_JITTER_GREY_RANGE[1]:
            return images_lhw3
        out = images_lhw3
        for k in order:
            if k == 0:
                out = out.clamp(min=0.0) ** gamma
            elif k == 1:
                out = out * contrast
            else:
                out = out + brightness
            out = out.clamp(0.0, 1.0)
        return out

    def batch(self, k: int, batch_size: int) -> dict[str, torch.Tensor]:
        """Batch number ``k`` of ``batch_size`` samples (deterministic in ``seed`` and ``k``)."""
        rng = np.random.default_rng([self.seed, int(k)])
        picks = rng.integers(0, len(self.samples), size=int(batch_size))
        aug = self.augmentation
        images, depths, poses, Ks = [], [], [], []
        for p in picks:
            scene, indices = self.samples[int(p)]
            indices = list(indices)
            if aug is not None and aug.random_reverse and rng.random() > 0.5:
                indices.reverse()
            frames = [self.frame(scene, i) for i in indices]
            image_lhw3 = torch.stack([f[0] for f in frames])
            depth_lhw = torch.stack([f[1] for f in frames])
            world_T_cam = torch.from_numpy(np.stack([self.scenes[scene].world_T_cam[i] for i in indices]))
            valid = depth_lhw[depth_lhw > 0]
            gt_range = (float(valid.min()), float(valid.max())) if valid.numel() else None
            scale = draw_scale(aug, rng, gt_range, self.plane_range)
            if aug is not None and aug.color_jitter:
                image_lhw3 = self._jitter(image_lhw3, rng)
            world_T_cam = world_T_cam.clone()
            world_T_cam[:, :3, 3] *= scale
            images.append((image_lhw3.permute(0, 3, 1, 2) - self._mean) / self._std)
            depths.append(depth_lhw[:, None] * scale)
            poses.append(world_T_cam.to(self.device, torch.float32))
            Ks.append(torch.as_tensor(self.scenes[scene].K_33, dtype=torch.float32, device=self.device))
        return {"images": torch.stack(images).contiguous(), "depths": torch.stack(depths).contiguous(),
                "world_T_cam": torch.stack(poses), "K": torch.stack(Ks)}
