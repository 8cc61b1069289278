"""Drift as real rigs have it: a miscalibrated encoder, a slipped encoder, a creeping base.

Encoder parts change only what the encoder reports (RigFrameData.motor_angle, motor.txt);
the rig still turns by the commanded angle, so images and ground truth stay as they were.
The creeping base is the opposite: the mount really moves, so ground truth and images
follow it, while the encoder and the calibration (T_world_base, the motor axis) know
nothing of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import make_transform, rotation_about_axis
from .noise import random_perpendicular

# Sequence-level draws (the creep's directions) come from their own stream, keyed apart
# from the per-frame streams SeedSequence([seed, index]), so they shift none of those.
_CREEP_STREAM_KEY = 0x63726565


@dataclass(frozen=True)
class EncoderSlip:
    """From frame `frame` on, the encoder reads `offset_deg` more than before (a skipped tooth)."""
    frame: int
    offset_deg: float


@dataclass(frozen=True)
class BaseCreep:
    """The mount shifts by `translation_mm` and tilts by `tilt_deg` per full turn of the motor."""
    translation_mm: float
    tilt_deg: float

    @property
    def active(self) -> bool:
        return self.translation_mm != 0.0 or self.tilt_deg != 0.0


def reported_angle(true_angle: float, index: int, scale: float, slip: EncoderSlip | None) -> float:
    """What the encoder says (rad) when the motor has turned `true_angle` at frame `index`."""
    angle = scale * true_angle if scale != 1.0 else true_angle
    if slip is not None and index >= slip.frame:
        angle += math.radians(slip.offset_deg)
    return angle


class CreepingBase:
    """T_base0_base(angle): where the creeping base is, relative to where it was calibrated.

    Translation and tilt grow linearly with the commanded motor angle (a steady settle of
    the mount), reaching the creep's magnitudes after one full turn. Their directions are
    random but fixed for a seed, and both are perpendicular to the motor axis: a mount
    slides over the floor and leans, it does not sink or spin.
    """

    def __init__(self, creep: BaseCreep, axis_direction: np.ndarray, seed: int):
        self.creep = creep
        axis = np.asarray(axis_direction, np.float64)
        axis = axis / np.linalg.norm(axis)
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_CREEP_STREAM_KEY,)))
        self.shift_direction = random_perpendicular(axis, rng)
        self.tilt_axis = random_perpendicular(axis, rng)

    def transform(self, angle: float) -> np.ndarray:
        progress = angle / (2.0 * np.pi)
        return make_transform(rotation_about_axis(self.tilt_axis, progress * math.radians(self.creep.tilt_deg)),
                              progress * self.creep.translation_mm * 1e-3 * self.shift_direction)



# Each leg of the base's odometry draws from a stream of its own, keyed by the leg.
_ODOMETRY_STREAM_KEY = 0x6f646f6d


def odometry_reading(bases: list[np.ndarray], drift: float, axis_direction: np.ndarray, seed: int) -> np.ndarray:
    """T_odom_base at the last of `bases` (T_world_base of each station the base stood at, in
    the order it drove them): odom is where the base stood first, and each leg between
    stations is measured with an error that grows with its length, as wheel odometry's
    does. A leg of length d comes out `drift` x d off in a random direction across the axis,
    and turned `drift` x d radians (d in metres) too far or too short about the axis.
    Errors add up leg by leg, so a later station's reading extends an earlier one's."""
    axis = np.asarray(axis_direction, np.float64)
    axis = axis / np.linalg.norm(axis)
    reading = np.eye(4)
    for leg, (start, end) in enumerate(zip(bases, bases[1:])):
        T_start_end = np.linalg.inv(start) @ end
        length = float(np.linalg.norm(T_start_end[:3, 3]))
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_ODOMETRY_STREAM_KEY, leg)))
        shift = random_perpendicular(axis, rng) * drift * length
        turn = rotation_about_axis(axis, float(rng.choice([-1.0, 1.0])) * drift * length)
        measured = T_start_end.copy()
        measured[:3, 3] += shift
        measured[:3, :3] = turn @ measured[:3, :3]
        reading = reading @ measured
    return reading
