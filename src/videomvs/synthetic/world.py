"""A synthetic scene: a seeded room + trajectory + camera, rendered frame by frame in memory.

The worlds (:data:`~videomvs.synthetic.world_registry.WORLDS`) share the camera, the trajectories and the sensor
effects: ``procedural`` (analytic primitives with procedural textures, :mod:`videomvs.synthetic.procedural`; always
available) and ``rooms`` (furniture models and photo textures from Debian packages as triangle meshes,
:mod:`videomvs.synthetic.rooms`, ray-cast with Open3D). What differs between them is in
:mod:`videomvs.synthetic.world_registry`; this module holds the configuration and the shared rendering.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F

from videomvs.errors import ConfigError
from videomvs.synthetic.intrinsics import HFOV_RANGE_DEG, WIDE_HFOV_RANGE_DEG, sample_intrinsics
from videomvs.synthetic.meshworld import MeshWorld
from videomvs.synthetic.render import RenderOutput, limit_cpu_threads
from videomvs.synthetic.procedural import GeneratedScene
from videomvs.synthetic.trajectory import generate_trajectory, smooth_noise
from videomvs.synthetic.world_registry import WORLDS, get_world, world_specific_options, worlds_with

#: The world options that close the sim-to-real gap (fields of :class:`SyntheticConfig`, all off by default).
WORLD_OPTIONS = ("clutter", "photo_surfaces", "glossy", "lighting", "handheld", "wide_fov", "sensor",
                 "rolling_shutter")
#: The options that only the rooms world has.
ROOMS_OPTIONS = WORLDS["rooms"].options


@dataclass
class SyntheticConfig:
    """Parameters of one synthetic posed RGB-D video; the same values give identical frames."""

    seed: int = 0
    """Random seed: it determines the room, objects, textures, lights, trajectory, intrinsics and noise."""
    world: str = "procedural"
    """Which world, a name in :data:`~videomvs.synthetic.world_registry.WORLDS`: "procedural" (boxes, spheres,
    cylinders, panels with procedural textures; always available) or "rooms" (furnished rooms from the Sweet Home 3D
    furniture models and photo textures; needs the Debian packages that `make venv` installs, see
    docs/synthetic.md)."""
    n_frames: int = 200
    """Number of frames."""
    width: int = 320
    """Image width in pixels."""
    height: int = 256
    """Image height in pixels."""
    n_objects: int | None = None
    """Number of objects in the room (0–60); None draws 10–40 depending on the floor area. In the rooms world:
    furniture pieces (small objects on tables and shelves come on top); None draws 8–40 by the floor area."""
    fps: float = 30.0
    """Frame rate (Hz) that the trajectory speeds refer to."""
    min_speed: float = 0.1
    """Slowest walking speed while moving (m/s); pauses have speed 0."""
    max_speed: float = 0.5
    """Fastest walking speed (m/s)."""
    hfov_deg: float | None = None
    """Horizontal field of view in degrees; None draws it in [55, 70]."""
    noise_std: float = 1.5
    """Standard deviation of the Gaussian sensor noise, in 8-bit grey levels (0 = none)."""
    exposure_jitter: float = 0.0
    """Standard deviation of the slowly varying log exposure gain (e.g. 0.1 ≈ ±10 %; 0 = constant exposure)."""
    blur_sigma: float = 0.0
    """Largest per-frame Gaussian blur sigma in pixels (each frame draws one in [0, blur_sigma]; 0 = sharp)."""
    texture_size: int = 256
    """Side of each surface texture in texels (power of two); in the rooms world the longest side of the photo and
    model textures."""
    clutter: bool = False
    """Rooms world: many more small objects (the catalog's small models, scaled 0.7–1.4× and turned at random) on
    tables, desks, shelves, dressers, kitchen counters and on the floor along walls and furniture
    (:mod:`videomvs.synthetic.clutter`)."""
    photo_surfaces: bool = False
    """Rooms world: photographic floor, wall and furniture textures from the ``ufoai-textures`` package (wood,
    tiles, carpet, fabric, plaster, brick, concrete, metal) at a random metric scale, and a random hue, saturation
    and brightness for every material (:mod:`videomvs.synthetic.surfaces`)."""
    glossy: bool = False
    """Rooms world: specular (Blinn-Phong) highlights on part of the materials: polished floors, lacquered and
    metal furniture (:mod:`videomvs.synthetic.surfaces`; a cheap approximation: highlights, no reflections)."""
    lighting: bool = False
    """Rooms world: lighting variety: sunlight through the windows (a shadowed directional light), extra lamps,
    and dark rooms (:mod:`videomvs.synthetic.lighting`)."""
    handheld: bool = False
    """Hand-held or head-mounted motion: walking at 0.3–1.2 m/s (replaces min_speed/max_speed), pans up to about
    60°/s, more roll and shake, head bob (:mod:`videomvs.synthetic.motion`)."""
    wide_fov: bool = False
    """Draw the horizontal field of view in 50–90° (phones, Kinect, HoloLens) instead of 55–70° (unless
    hfov_deg is set)."""
    sensor: bool = False
    """The sensor of real captures: motion blur over the exposure time, auto-exposure and white-balance drift,
    vignetting, signal-dependent noise, JPEG compression (:mod:`videomvs.synthetic.sensor`)."""
    rolling_shutter: bool = False
    """Rolling shutter: image rows exposed one after the other over a 15–33 ms readout
    (:mod:`videomvs.synthetic.sensor`)."""

    def validate(self) -> None:
        """Raise :class:`~videomvs.errors.ConfigError` if a value is out of range."""
        world = get_world(self.world)
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be ≥ 1, got {self.n_frames}")
        if self.width < 8 or self.height < 8:
            raise ConfigError(f"image size must be at least 8x8, got {self.width}x{self.height}")
        if self.n_objects is not None and not 0 <= self.n_objects <= 60:
            raise ConfigError(f"n_objects must be in [0, 60], got {self.n_objects}")
        if not self.fps > 0:
            raise ConfigError(f"fps must be positive, got {self.fps}")
        if not 0 <= self.min_speed <= self.max_speed <= 3.0:
            raise ConfigError(f"need 0 ≤ min_speed ≤ max_speed ≤ 3 m/s, got {self.min_speed}, {self.max_speed}")
        if self.hfov_deg is not None and not 20.0 <= self.hfov_deg <= 120.0:
            raise ConfigError(f"hfov_deg must be in [20, 120], got {self.hfov_deg}")
        if self.noise_std < 0 or self.exposure_jitter < 0 or self.blur_sigma < 0:
            raise ConfigError("noise_std, exposure_jitter and blur_sigma must be ≥ 0")
        if self.texture_size < 8 or self.texture_size & (self.texture_size - 1):
            raise ConfigError(f"texture_size must be a power of two ≥ 8, got {self.texture_size}")
        specific = world_specific_options()
        missing = [name for name in WORLD_OPTIONS if name in specific and getattr(self, name)
                   and name not in world.options]
        if missing:
            need = " or ".join(f"world={name!r}" for name in worlds_with(missing)) or "another world"
            raise ConfigError(f"{', '.join(missing)} need {need}, got {self.world!r}")

    def with_options(self, names: "tuple[str, ...] | list[str]") -> "SyntheticConfig":
        """A copy with the named world options (:data:`WORLD_OPTIONS`) switched on; options that only other worlds
        have (e.g. the rooms world's :data:`ROOMS_OPTIONS`) are skipped, as in the procedural world.

        Raises:
            ConfigError: an unknown option name.
        """
        unknown = sorted(set(names) - set(WORLD_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown world option(s) {unknown}; known: {', '.join(WORLD_OPTIONS)}")
        world = WORLDS.get(self.world)
        own = world.options if world is not None else ()
        specific = world_specific_options()
        on = {n: True for n in names if n in own or n not in specific}
        return dataclasses.replace(self, **on)

    def option_rng(self, name: str) -> np.random.Generator:
        """The random stream of world option ``name``: independent of the scene's main stream, so switching an
        option on leaves everything else drawn from the seed as it was."""
        return np.random.default_rng([self.seed, 0x5EED, WORLD_OPTIONS.index(name)])


@dataclass
class SyntheticFrame:
    """One frame: ``image_hw3`` uint8 RGB, ``depth_hw`` float32 metres (camera z), ``world_T_cam`` (4, 4), ``K_33``."""

    index: int
    image_hw3: np.ndarray
    depth_hw: np.ndarray
    world_T_cam: np.ndarray
    K_33: np.ndarray


class SyntheticScene:
    """A seeded synthetic scene: room, objects, textures, lights, trajectory and intrinsics.

    Construction draws everything from ``numpy.random.default_rng(config.seed)`` (same seed ⇒ same scene);
    frames are rendered on demand, in any order, on ``device`` (with ``cpu_threads`` torch threads on the CPU, see
    :func:`~videomvs.synthetic.render.limit_cpu_threads`).

    Attributes:
        config: the configuration.
        K_33: (3, 3) float64 intrinsics at ``config.width × config.height``.
        world_T_cam: (N, 4, 4) float64 camera-to-world poses.
        world: the :class:`~videomvs.synthetic.world_registry.World` of ``config.world``.
        generated: the room geometry, free-space map and points of interest: a
            :class:`~videomvs.synthetic.procedural.GeneratedScene` (procedural world) or a
            :class:`~videomvs.synthetic.meshworld.MeshWorld` (rooms world).
    """

    def __init__(self, config: SyntheticConfig, *, device: str | torch.device = "cpu",
                 cpu_threads: int | None = 1) -> None:
        config.validate()
        self.config = config
        rng = np.random.default_rng(config.seed)
        self._device = torch.device(device)
        self.world = get_world(config.world)
        self.generated: GeneratedScene | MeshWorld = self.world.generate(rng, config)
        self.K_33 = sample_intrinsics(rng, config.width, config.height, config.hfov_deg,
                                      WIDE_HFOV_RANGE_DEG if config.wide_fov else HFOV_RANGE_DEG)
        motion, speeds = None, (config.min_speed, config.max_speed)
        if config.handheld:
            from videomvs.synthetic.motion import WALKING_SPEED, draw_profile

            motion, speeds = draw_profile(config.option_rng("handheld")), WALKING_SPEED
        self.world_T_cam = generate_trajectory(rng, self.generated.free_space, self.generated.targets,
                                               config.n_frames, fps=config.fps, speed_range=speeds,
                                               look_distance=self.world.look_distance(), motion=motion)
        n = config.n_frames
        self._log_gain = smooth_noise(rng, n, 1.5 * config.fps, config.exposure_jitter)
        self._blur = rng.uniform(0.0, 1.0, n) * config.blur_sigma
        self._noise_seed = int(rng.integers(2**62))
        self.renderer = self.world.renderer(self.generated, self.K_33, config, device=device,
                                            cpu_threads=cpu_threads)
        self.cpu_threads = cpu_threads
        self._gain = self._auto_exposure() if self.world.auto_exposure else 1.0
        self.sensor = None
        if config.sensor or config.rolling_shutter:
            from videomvs.synthetic.sensor import draw_sensor

            self.sensor = draw_sensor(config.option_rng("sensor"), n, config.fps, sensor=config.sensor,
                                      rolling_shutter=config.rolling_shutter, darkness=self._gain)

    def __len__(self) -> int:
        return self.config.n_frames

    @property
    def device(self) -> torch.device:
        """Device that frames are returned on (the rooms world ray-casts on the CPU and moves them there)."""
        return self._device

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        return i % len(self)

    def render_raw(self, i: int) -> RenderOutput:
        """Noise-free render of frame ``i`` (torch tensors on the renderer's device, the CPU for the rooms world;
        see :class:`RenderOutput`)."""
        return self.renderer.render(self.world_T_cam[self._index(i)])

    def render_torch(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame ``i`` as tensors on the device, with exposure, blur and sensor noise applied.

        Returns:
            ``(image_hw3, depth_hw)``: (H, W, 3) uint8 RGB and (H, W) float32 depth in metres.
        """
        with torch.no_grad(), limit_cpu_threads(self.cpu_threads, self.device):
            return self._render_torch(self._index(i))

    def _auto_exposure(self) -> float:
        """One exposure gain for the whole scene (worlds with ``auto_exposure``: rooms), as a camera's auto-exposure would settle on:
        the 95th percentile of brightness over a few frames maps to 0.9 (gain clipped to [0.4, 2.5])."""
        n = len(self)
        picks = sorted({0, n // 3, (2 * n) // 3})
        values = torch.cat([self.renderer.render(self.world_T_cam[i]).image_hw3.reshape(-1) for i in picks])
        p95 = float(torch.quantile(values[:: max(len(values) // 100_000, 1)].float(), 0.95))
        return float(np.clip(0.9 / max(p95, 1e-3), 0.4, 2.5))

    def _render_torch(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        if self.sensor is not None:
            return self._render_sensor(i)
        out = self.renderer.render(self.world_T_cam[i])
        image, depth = out.image_hw3.to(self.device), out.depth_hw.to(self.device)
        gain = self._gain * math.exp(self._log_gain[i])
        if gain != 1.0:
            image = image * gain
        if self._blur[i] >= 0.3:
            image = _gaussian_blur_hw3(image, float(self._blur[i]))
        image = image * 255.0
        if self.config.noise_std > 0:
            image = self._add_noise(image, i, self.config.noise_std)
        return image.round_().clamp_(0.0, 255.0).to(torch.uint8), depth

    def _add_noise(self, image: torch.Tensor, i: int, std: float | torch.Tensor) -> torch.Tensor:
        """``image + std · N(0, 1)`` with frame ``i``'s own noise stream (``std``: a number or a per-pixel map)."""
        gen = torch.Generator(device=self.device)
        gen.manual_seed((self._noise_seed + i * 1_000_003) % (2**63))
        noise = torch.randn(image.shape, generator=gen, device=self.device, dtype=torch.float32)
        return image + std * noise

    def _render_sensor(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frame ``i`` through :attr:`sensor` (see :mod:`videomvs.synthetic.sensor`): the renders over the
        exposure (and readout) window mixed row by row in linear light, exposure and white-balance gains,
        vignetting, the per-frame blur of ``blur_sigma``, read + shot noise, JPEG. Depth: the render at the pose."""
        from videomvs.synthetic import sensor as sensor_mod

        model, cfg = self.sensor, self.config
        focal = float(math.sqrt(self.K_33[0, 0] * self.K_33[1, 1]))
        window = model.exposure_s + model.readout_s
        times = sensor_mod.render_times(model, sensor_mod.image_motion_px(self.world_T_cam, i, cfg.fps, focal,
                                                                          window))
        weights = torch.from_numpy(sensor_mod.row_weights(model, times, cfg.height).astype(np.float32))
        linear, depth = None, None
        for m, tau in enumerate(times):
            pose = sensor_mod.interpolate_pose(self.world_T_cam, i + float(tau) * cfg.fps)
            out = self.renderer.render(pose)
            if abs(float(tau)) < 1e-12:
                depth = out.depth_hw.to(self.device)
            part = out.image_hw3.to(self.device).square() * weights[:, m].to(self.device)[:, None, None]
            linear = part if linear is None else linear + part
        image = linear.sqrt()
        gain = self._gain * math.exp(self._log_gain[i])
        if model.photometric:
            gain *= math.exp(float(model.log_ae_n[i]))
            wb = torch.from_numpy(np.exp(model.log_wb_n3[i]).astype(np.float32)).to(self.device)
            image = image * wb * sensor_mod.vignette_hw(model, cfg.width, cfg.height).to(self.device)
        image = image * gain
        if self._blur[i] >= 0.3:
            image = _gaussian_blur_hw3(image, float(self._blur[i]))
        image = image * 255.0
        std = float(cfg.noise_std)
        if model.photometric:
            std = (cfg.noise_std ** 2 + model.shot * image.clamp(0.0, 255.0)).sqrt()
        if cfg.noise_std > 0 or model.photometric:
            image = self._add_noise(image, i, std)
        image = image.round_().clamp_(0.0, 255.0).to(torch.uint8)
        if model.photometric:
            image = torch.from_numpy(sensor_mod.jpeg_roundtrip(image.cpu().numpy(), int(model.jpeg_quality_n[i])))
        return image.to(self.device), depth

    def render(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``: ``(image_hw3, depth_hw)``, (H, W, 3) uint8 RGB and (H, W) float32 metres (camera z)."""
        image, depth = self.render_torch(i)
        return image.cpu().numpy(), depth.cpu().numpy()

    def frames(self) -> Iterator[SyntheticFrame]:
        """All frames in order, rendered one at a time."""
        for i in range(len(self)):
            image, depth = self.render(i)
            yield SyntheticFrame(i, image, depth, self.world_T_cam[i].copy(), self.K_33.copy())


def _gaussian_blur_hw3(image_hw3: torch.Tensor, sigma: float) -> torch.Tensor:
    radius = max(int(math.ceil(2.5 * sigma)), 1)
    x = torch.arange(-radius, radius + 1, dtype=torch.float32, device=image_hw3.device)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    img = image_hw3.permute(2, 0, 1).unsqueeze(1)  # (3, 1, H, W)
    img = F.conv2d(F.pad(img, (radius, radius, 0, 0), mode="replicate"), kernel.view(1, 1, 1, -1))
    img = F.conv2d(F.pad(img, (0, 0, radius, radius), mode="replicate"), kernel.view(1, 1, -1, 1))
    return img.squeeze(1).permute(1, 2, 0)
