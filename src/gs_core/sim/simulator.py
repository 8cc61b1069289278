"""The rotating-rig sequence: configuration, ground-truth poses and per-frame images."""
from __future__ import annotations

import dataclasses
import math
from typing import Iterator

import numpy as np

from ..frames import CameraImage, ImageTime, RigFrameData
from ..geometry import make_transform, rotation_about_axis
from ..rig import DEFAULT_CAMERA_ARM_M, DEFAULT_CAMERA_PITCH_DEG, DEFAULT_CAMERA_SPACING_M, CameraModel, Rig, \
    default_rig
from . import disparity, noise
from .drift import BaseCreep, CreepingBase, EncoderSlip, odometry_reading, reported_angle
from .effects import REALISTIC, CameraEffects, apply_color, apply_depth
from .renderer import SceneRenderer
from .choices import DEPTH_NOISE_NAMES
from .scenes import SCENES, load_scene

START_TIME_S = 1700000000.0
# A default sequence turns a little past a full circle, so it closes its own loop.
DEFAULT_TURN_DEG = 370.0
DEPTH_NOISE_MODELS = DEPTH_NOISE_NAMES


@dataclasses.dataclass(frozen=True)
class NoiseVariant:
    """What a named noise variant turns on; SimConfig's own fields override the last three."""
    axis_wobble: bool
    colour: bool
    depth: str
    encoder_scale: float = 1.0
    base_creep: tuple[float, float] = (0.0, 0.0)     # mm, degrees per turn
    effects: CameraEffects = CameraEffects()        # real cameras' clocks, optics, noise, compression


NOISE_VARIANTS: dict[str | None, NoiseVariant] = {
    None: NoiseVariant(axis_wobble=False, colour=False, depth="none"),
    # The paper's noisy variant.
    "n1": NoiseVariant(axis_wobble=True, colour=True, depth="n1"),
    # n1 with the drift of a real rig: a 0.5 % encoder scale error and a creeping base.
    "n2": NoiseVariant(axis_wobble=True, colour=True, depth="n1", encoder_scale=1.005, base_creep=(5.0, 0.2)),
    # n1 through real cameras (sim/effects.py REALISTIC): own clocks, auto-exposure, vignetting,
    # blur, shot noise, JPEG, a depth range and a registration offset. The effects' shot and
    # read noise stand in for n1's colour noise.
    "r1": NoiseVariant(axis_wobble=True, colour=False, depth="n1", effects=REALISTIC),
}
NOISE_MODELS = tuple(NOISE_VARIANTS)


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """What to simulate.

    `frames`: None gives enough frames to turn DEFAULT_TURN_DEG degrees. `seed` drives the
    noise only; the scenes themselves are fixed. `noise` names a variant (NOISE_VARIANTS);
    `depth_noise`, `encoder_scale` and `base_creep` left at None take the variant's value,
    and given, replace it (so `noise="n2", base_creep=(0, 0)` is n2 without creep).

    `encoder_scale` k: the encoder reports k times the angle turned. `encoder_slip`
    (frame, degrees): from that frame on it reports that much more. `base_creep` (mm,
    degrees): the mount shifts and tilts by that much per turn (ground truth follows, the
    encoder and the calibration do not). `rig_spacing` (m, vertical distance between
    neighbouring cameras), `rig_pitch_deg` (of up and down) and `rig_arm` (m, from the
    motor axis) set the rig's geometry. `fps`: frames a second (the stamps' spacing); the rig
    turns deg_per_frame * fps degrees a second, so a bag of it replayed in real time arrives
    at that rate. `effects` (sim/effects.py), given, replaces the variant's camera effects.
    `station` (dx, dy metres, yaw degrees): the rig stands that far from the scene's stand,
    turned about its axis by yaw, as a robot carrying it to the next station leaves it.
    `start_s`: the turn begins that many seconds after the first station's (stations are
    turns at different times). `odometry_drift` (a fraction, e.g. 0.03 for 3 %), given, gives
    the base odometry's reading at this station (T_odom_base, sim/drift.odometry_reading):
    odom starts at the first of `route` (the stations the base stood at before this one, in
    order, each as `station` is given), or here when `route` is empty.
    """
    scene: str = "room"
    deg_per_frame: float = 3.0
    noise: str | None = None
    frames: int | None = None
    width: int = 320
    height: int = 240
    seed: int = 0
    depth_noise: str | None = None
    encoder_scale: float | None = None
    encoder_slip: tuple[int, float] | None = None
    base_creep: tuple[float, float] | None = None
    rig_spacing: float = DEFAULT_CAMERA_SPACING_M
    rig_pitch_deg: float = DEFAULT_CAMERA_PITCH_DEG
    rig_arm: float = DEFAULT_CAMERA_ARM_M
    fps: float = 30.0
    effects: CameraEffects | None = None
    station: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_s: float = 0.0
    odometry_drift: float | None = None
    route: tuple[tuple[float, float, float], ...] = ()

    def __post_init__(self):
        if self.scene not in SCENES:
            raise ValueError(f"unknown scene {self.scene!r} (scenes: {', '.join(SCENES)})")
        if self.noise not in NOISE_MODELS:
            raise ValueError(f"unknown noise model {self.noise!r} (choose from {NOISE_MODELS})")
        if not (math.isfinite(self.deg_per_frame) and self.deg_per_frame > 0):
            raise ValueError(f"deg_per_frame must be a positive number, got {self.deg_per_frame!r}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number, got {self.fps!r}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"frames must be at least 1, got {self.frames!r}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.depth_noise is not None and self.depth_noise not in DEPTH_NOISE_MODELS:
            raise ValueError(f"unknown depth noise model {self.depth_noise!r} (choose from {DEPTH_NOISE_MODELS})")
        if self.encoder_scale is not None and not (math.isfinite(self.encoder_scale) and self.encoder_scale > 0):
            raise ValueError(f"encoder_scale must be a positive number, got {self.encoder_scale!r}")
        if self.encoder_slip is not None and (len(self.encoder_slip) != 2 or int(self.encoder_slip[0]) < 0
                                              or not math.isfinite(self.encoder_slip[1])):
            raise ValueError(f"encoder_slip must be (frame >= 0, degrees), got {self.encoder_slip!r}")
        if self.base_creep is not None and (len(self.base_creep) != 2
                                            or not all(math.isfinite(v) for v in self.base_creep)):
            raise ValueError(f"base_creep must be (mm, degrees), got {self.base_creep!r}")
        for station in (self.station, *self.route):
            if len(station) != 3 or not all(math.isfinite(v) for v in station):
                raise ValueError(f"a station must be (dx m, dy m, yaw degrees), got {station!r}")
        if self.odometry_drift is not None and not (math.isfinite(self.odometry_drift) and
                                                    0 <= self.odometry_drift < 1):
            raise ValueError(f"odometry_drift must be a fraction in [0, 1), got {self.odometry_drift!r}")
        for name in ("rig_spacing", "rig_pitch_deg", "rig_arm", "start_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)!r}")

    @property
    def variant(self) -> NoiseVariant:
        """The noise variant with this configuration's overrides applied."""
        base = NOISE_VARIANTS[self.noise]
        return dataclasses.replace(
            base, depth=base.depth if self.depth_noise is None else self.depth_noise,
            encoder_scale=base.encoder_scale if self.encoder_scale is None else float(self.encoder_scale),
            base_creep=base.base_creep if self.base_creep is None else tuple(float(v) for v in self.base_creep),
            effects=base.effects if self.effects is None else self.effects)

    @property
    def num_frames(self) -> int:
        if self.frames is not None:
            return self.frames
        return math.ceil(DEFAULT_TURN_DEG / self.deg_per_frame) + 1


class RigSimulator:
    """Renders a rotating-rig sequence in a scene; a context manager that frees its GL objects.

    Frames can be produced in any order: frame i's noise comes from its own random stream
    derived from (seed, i), so `frame(i)` gives the same data however it is reached. Models
    added after n1 draw from streams of their own, so they leave n1's draws as they were.
    """

    def __init__(self, config: SimConfig | None = None):
        self.config = config or SimConfig()
        self.variant = self.config.variant
        self.scene = load_scene(self.config.scene)
        c = self.config
        rig = default_rig(c.width, c.height, spacing=c.rig_spacing, pitch_deg=c.rig_pitch_deg, arm=c.rig_arm)
        # The rig's nominal rate matches the sequence, so a calibration saved from it is consistent.
        self.rig: Rig = dataclasses.replace(
            rig, frame_rate_hz=float(c.fps), rate_rad_per_s=math.radians(c.deg_per_frame * c.fps))
        self.T_world_base: np.ndarray = self._station_base(c.station)
        creep = BaseCreep(*self.variant.base_creep)
        self._creep = CreepingBase(creep, self.rig.axis_direction, c.seed) if creep.active else None
        self._slip = None if c.encoder_slip is None else EncoderSlip(int(c.encoder_slip[0]),
                                                                     float(c.encoder_slip[1]))
        self._renderer = SceneRenderer(self.scene)

    def _station_base(self, station: tuple[float, float, float]) -> np.ndarray:
        dx, dy, yaw_deg = station
        return make_transform(np.eye(3), np.array([dx, dy, 0.0])) @ self.scene.T_world_base \
            @ make_transform(rotation_about_axis(self.rig.axis_direction, math.radians(yaw_deg)), np.zeros(3))

    @property
    def T_odom_base(self) -> np.ndarray | None:
        """The base odometry's reading here, None without odometry."""
        c = self.config
        if c.odometry_drift is None:
            return None
        bases = [self._station_base(station) for station in (*c.route, c.station)]
        return odometry_reading(bases, c.odometry_drift, self.rig.axis_direction, c.seed)

    @property
    def num_frames(self) -> int:
        return self.config.num_frames

    def nominal_angle(self, index: int) -> float:
        """The commanded motor angle (rad) at frame `index`: what a perfect encoder reports."""
        return math.radians(index * self.config.deg_per_frame)

    def encoder_angle(self, index: int, after_s: float = 0.0) -> float:
        """The encoder's reading (rad) `after_s` seconds after frame `index`'s trigger, with its
        scale error and slip."""
        return reported_angle(self.nominal_angle(index) + self.rate_rad_per_s * after_s, index,
                              self.variant.encoder_scale, self._slip)

    @property
    def rate_rad_per_s(self) -> float:
        return math.radians(self.config.deg_per_frame * self.config.fps)

    def base_pose(self, index: int) -> np.ndarray:
        """T_world_base at frame `index`: the calibrated one, moved by the creep if any."""
        if self._creep is None:
            return self.T_world_base
        return self.T_world_base @ self._creep.transform(self.nominal_angle(index))

    def timestamp(self, index: int) -> float:
        return START_TIME_S + self.config.start_s + index / self.rig.frame_rate_hz

    def render(self, camera: CameraModel, T_world_cam: np.ndarray) -> CameraImage:
        """The noise-free image of any camera at any pose in this scene."""
        rgb, depth = self._renderer.render(camera, T_world_cam)
        return CameraImage(rgb, depth)

    def frame(self, index: int) -> RigFrameData:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"frame {index} is outside the sequence of {self.num_frames} frames")
        angle = self.nominal_angle(index)
        variant = self.variant
        cameras = self.rig.cameras
        seeds = np.random.SeedSequence([self.config.seed, index])
        streams = [np.random.default_rng(s) for s in seeds.spawn(1 + len(cameras))]
        # Spawned after n1's streams, so they are new children and n1's stay as they were.
        disparity_streams = ([np.random.default_rng(s) for s in seeds.spawn(len(cameras))]
                             if variant.depth == "kinect-disparity" else [None] * len(cameras))
        if variant.axis_wobble:
            motor = noise.perturbed_motor_transform(self.rig, angle, streams[0])
        else:
            motor = self.rig.motor_transform(angle)
        T_world_trigger = self.base_pose(index) @ motor
        effects = variant.effects
        # Drawn after every other model's streams, so those stay as they were.
        effect_streams = [np.random.default_rng(s) for s in seeds.spawn(len(cameras))] if effects.photometric \
            else [None] * len(cameras)
        middle = [c.name for c in cameras].index(self.rig.middle_camera)
        if effects.clock_offset_s(middle):
            raise ValueError("the middle camera's clock offset must be 0: its colour stamp is the frame's")
        reference = effects.color_offset_s(middle)
        images = {}
        for k, (cam, rng, disparity_rng, effect_rng) in enumerate(zip(cameras, streams[1:], disparity_streams,
                                                                      effect_streams)):
            color_after = effects.color_offset_s(k)
            depth_after = color_after + effects.depth_offset_s(k)
            image = self.render(cam, self._at(T_world_trigger, color_after) @ cam.T_base_cam)
            rendered_depth = image.depth if depth_after == color_after else \
                self.render(cam, self._at(T_world_trigger, depth_after) @ cam.T_base_cam).depth
            # Colour before depth: n1 draws both from one stream, in this order.
            rgb = noise.colour_noise(image.rgb, rng) if variant.colour else image.rgb
            if variant.depth == "n1":
                depth = noise.kinect_depth(rendered_depth, rng)
            elif variant.depth == "kinect-disparity":
                depth = disparity.kinect_disparity_depth(rendered_depth, disparity_rng, cam.fx, cam.fy)
            else:
                depth = rendered_depth
            if effect_rng is not None:
                rgb = apply_color(rgb, effects, effect_rng)[0]
            depth = apply_depth(depth, effects)
            late = effects.clock_offset_s(k)          # stamped this long before the exposure
            images[cam.name] = CameraImage(rgb, depth, self._time(index, color_after - late, reference),
                                           self._time(index, depth_after - late, reference))
        return RigFrameData(index, self.timestamp(index) + reference, self.encoder_angle(index, reference), images,
                            self._at(T_world_trigger, reference))

    def _at(self, T_world_trigger: np.ndarray, after_s: float) -> np.ndarray:
        """The rig pose `after_s` seconds after the trigger: turned further about the motor axis."""
        return T_world_trigger if after_s == 0.0 else T_world_trigger @ self.rig.motor_transform(
            self.rate_rad_per_s * after_s)

    def _time(self, index: int, after_s: float, reference_s: float) -> ImageTime | None:
        """An image's own time, None where it is the frame's."""
        if after_s == reference_s:
            return None
        return ImageTime(self.timestamp(index) + after_s, self.encoder_angle(index, after_s))

    def frames(self) -> Iterator[RigFrameData]:
        for index in range(self.num_frames):
            yield self.frame(index)

    def close(self) -> None:
        self._renderer.release()

    def __enter__(self) -> "RigSimulator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
