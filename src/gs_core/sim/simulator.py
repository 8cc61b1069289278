"""The rotating-rig sequence: configuration, ground-truth poses and per-frame images."""
from __future__ import annotations

import dataclasses
import math
from typing import Iterator

import numpy as np

from ..frames import CameraImage, RigFrameData
from ..rig import CameraModel, Rig, default_rig
from . import noise
from .renderer import SceneRenderer
from .scenes import SCENES, load_scene

NOISE_MODELS = (None, "n1")
START_TIME_S = 1700000000.0
# A default sequence turns a little past a full circle, so it closes its own loop.
DEFAULT_TURN_DEG = 370.0


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """What to simulate.

    `frames`: None gives enough frames to turn DEFAULT_TURN_DEG degrees. `seed` drives the
    `n1` noise only; the scenes themselves are fixed.
    """
    scene: str = "room"
    deg_per_frame: float = 3.0
    noise: str | None = None
    frames: int | None = None
    width: int = 320
    height: int = 240
    seed: int = 0

    def __post_init__(self):
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r} (scenes: {', '.join(SCENES)})")
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"unknown noise model {self.noise!r} (choose from {NOISE_MODELS})")
        if not (math.isfinite(self.deg_per_frame) and self.deg_per_frame > 0):
            raise ValueError(f"deg_per_frame must be a positive number, got {self.deg_per_frame!r}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"frames must be at least 1, got {self.frames!r}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def num_frames(self) -> int:
        if self.frames is not None:
            return self.frames
        return math.ceil(DEFAULT_TURN_DEG / self.deg_per_frame) + 1


class RigSimulator:
    """Renders a rotating-rig sequence in a scene; a context manager that frees its GL objects.

    Frames can be produced in any order: frame i's noise comes from its own random stream
    derived from (seed, i), so `frame(i)` gives the same data however it is reached.
    """

    def __init__(self, config: SimConfig | None = None):
        self.config = config or SimConfig()
        self.scene = load_scene(self.config.scene)
        rig = default_rig(self.config.width, self.config.height)
        # The rig's nominal rate matches the sequence, so a calibration saved from it is consistent.
        self.rig: Rig = dataclasses.replace(
            rig, rate_rad_per_s=math.radians(self.config.deg_per_frame * rig.frame_rate_hz))
        self.T_world_base: np.ndarray = self.scene.T_world_base.copy()
        self._renderer = SceneRenderer(self.scene)

    @property
    def num_frames(self) -> int:
        return self.config.num_frames

    def nominal_angle(self, index: int) -> float:
        """The encoder's motor angle (rad) at frame `index`."""
        return math.radians(index * self.config.deg_per_frame)

    def timestamp(self, index: int) -> float:
        return START_TIME_S + index / self.rig.frame_rate_hz

    def render(self, camera: CameraModel, T_world_cam: np.ndarray) -> CameraImage:
        """The noise-free image of any camera at any pose in this scene."""
        rgb, depth = self._renderer.render(camera, T_world_cam)
        return CameraImage(rgb, depth)

    def frame(self, index: int) -> RigFrameData:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"frame {index} is outside the sequence of {self.num_frames} frames")
        angle = self.nominal_angle(index)
        streams = [np.random.default_rng(s)
                   for s in np.random.SeedSequence([self.config.seed, index]).spawn(1 + len(self.rig.cameras))]
        if self.config.noise == "n1":
            motor = noise.perturbed_motor_transform(self.rig, angle, streams[0])
        else:
            motor = self.rig.motor_transform(angle)
        T_world_rig = self.T_world_base @ motor
        images = {}
        for cam, rng in zip(self.rig.cameras, streams[1:]):
            image = self.render(cam, T_world_rig @ cam.T_base_cam)
            if self.config.noise == "n1":
                image = CameraImage(noise.colour_noise(image.rgb, rng), noise.kinect_depth(image.depth, rng))
            images[cam.name] = image
        return RigFrameData(index, self.timestamp(index), angle, images, T_world_rig)

    def frames(self) -> Iterator[RigFrameData]:
        for index in range(self.num_frames):
            yield self.frame(index)

    def close(self) -> None:
        self._renderer.release()

    def __enter__(self) -> "RigSimulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
