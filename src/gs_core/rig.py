"""The rotating three-camera rig: calibration, its YAML file, and camera poses.

Frames (REP-103): the rig base is x forward, y left, z up; cameras use the optical
convention (x right, y down, z forward). A camera's pose in the world is

    T_world_cam = T_world_base * Rot(axis, angle) * T_base_cam

where `Rot(axis, angle)` turns about the calibrated motor axis (a line in the base
frame) by the motor angle. `T_world_base * Rot(axis, angle)` is the *rig pose*: the one
unknown per frame that tracking solves, shared by the rigidly mounted cameras.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .durable import atomic_write_text
from .geometry import invert, look_at_rotation, matrix_to_quaternion, pose_to_transform, rotation_about_line

# The level camera: keyframe images, loop detection and the report's figures use it.
MIDDLE_CAMERA = "mid"
DEFAULT_CAMERA_NAMES = ("up", MIDDLE_CAMERA, "down")
# Limits a calibration from a file or the domain must stay within: a 1e9 x 1e9 camera would
# make every render allocate gigabytes, a 50k-deep YAML would exhaust the parser's stack.
MAX_CALIBRATION_BYTES = 1 << 20
MAX_IMAGE_SIDE = 8192
MAX_REGISTRATION_PX = 8.0      # a depth image further off its colour image is a wrong calibration
MAX_TIME_OFFSET_S = 0.5       # half a second off is a wrong clock, not a latency
MAX_CAMERAS = 16
MAX_TRANSLATION_M = 100.0


class CalibrationError(ValueError):
    """A rig calibration that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class CameraModel:
    name: str
    width: int
    height: int
    K: np.ndarray                      # 3x3 pinhole intrinsics
    T_base_cam: np.ndarray             # 4x4, optical camera frame -> rig base at motor angle 0
    distortion_model: str = "plumb_bob"
    D: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    depth_scale: float = 1000.0        # stored depth units per metre (1000: 16-bit millimetres)
    # Lens falloff: an image is exp(a r^2 + b r^4) times as bright as the scene, r the distance
    # from the image centre over the half-diagonal (gs_core.vignetting); (0, 0): none.
    vignetting: tuple[float, float] = (0.0, 0.0)
    # How far the depth image is registered off the colour image: depth pixel (u, v) sees what
    # colour pixel (u - dx, v - dy) sees (gs_core.image_time). A pixel off tilts every slanted
    # surface and costs ten times the ATE; a room without depth edges gives nothing to
    # estimate it from, so it is calibrated (against a target with depth edges).
    depth_registration_px: tuple[float, float] = (0.0, 0.0)
    # How long after its stamps this camera's images were exposed (driver latency, a host
    # clock's stamps): added to its stamps where frames assemble from image topics, so each
    # image takes the encoder's angle of its exposure. gs_core.clock_offsets estimates it.
    time_offset_s: float = 0.0

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    def with_corrections_of(self, calibrated: "CameraModel") -> "CameraModel":
        """This camera (from a camera_info) with what only a calibration file gives: the
        vignetting, the depth registration and the clock offset."""
        return dataclasses.replace(self, vignetting=calibrated.vignetting,
                                   depth_registration_px=calibrated.depth_registration_px,
                                   time_offset_s=calibrated.time_offset_s)

    def scaled(self, width: int, height: int) -> "CameraModel":
        """The same camera at another resolution (pixel-centre-consistent scaling of K)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (self.K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (self.K[1, 2] + 0.5) * sy - 0.5
        return dataclasses.replace(self, width=width, height=height, K=K)


@dataclass(frozen=True)
class Rig:
    cameras: tuple[CameraModel, ...]
    axis_point: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axis_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    rate_rad_per_s: float = np.deg2rad(90.0)   # nominal motor rate
    frame_rate_hz: float = 30.0
    name: str = "rig"

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(cam.name for cam in self.cameras)

    @property
    def middle_camera(self) -> str:
        """MIDDLE_CAMERA, or the first camera of a rig that has none by that name."""
        return MIDDLE_CAMERA if MIDDLE_CAMERA in self.camera_names else self.camera_names[0]

    @property
    def time_offsets_s(self) -> dict[str, float]:
        """Each camera's time_offset_s, for FrameAssembler."""
        return {cam.name: cam.time_offset_s for cam in self.cameras}

    def camera(self, name: str) -> CameraModel:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"rig {self.name!r} has no camera {name!r} (cameras: {', '.join(self.camera_names)})")

    def motor_transform(self, angle: float) -> np.ndarray:
        """Rot(axis, angle): the turn of the rig head about the motor axis, in the base frame."""
        return rotation_about_line(self.axis_point, self.axis_direction, angle)

    def rig_pose(self, T_world_base: np.ndarray, angle: float) -> np.ndarray:
        return T_world_base @ self.motor_transform(angle)

    def base_pose(self, T_world_rig: np.ndarray, angle: float) -> np.ndarray:
        """T_world_base: where the mount is when the head, turned by `angle`, is at T_world_rig."""
        return T_world_rig @ invert(self.motor_transform(angle))

    def camera_pose(self, T_world_rig: np.ndarray, camera: str | CameraModel) -> np.ndarray:
        cam = camera if isinstance(camera, CameraModel) else self.camera(camera)
        return T_world_rig @ cam.T_base_cam

    def scaled(self, width: int, height: int) -> "Rig":
        return Rig(tuple(c.scaled(width, height) for c in self.cameras), self.axis_point,
                   self.axis_direction, self.rate_rad_per_s, self.frame_rate_hz, self.name)

    # --- YAML -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        cams = []
        for cam in self.cameras:
            translation = cam.T_base_cam[:3, 3]
            quat = matrix_to_quaternion(cam.T_base_cam[:3, :3])
            cams.append({
                "name": cam.name,
                "width": int(cam.width),
                "height": int(cam.height),
                "K": [float(v) for v in cam.K.reshape(-1)],
                "distortion_model": cam.distortion_model,
                "D": [float(v) for v in cam.D],
                "depth_scale": float(cam.depth_scale),
                **({"vignetting": [float(v) for v in cam.vignetting]} if any(cam.vignetting) else {}),
                **({"depth_registration_px": [float(v) for v in cam.depth_registration_px]}
                   if any(cam.depth_registration_px) else {}),
                **({"time_offset_s": float(cam.time_offset_s)} if cam.time_offset_s else {}),
                "T_base_cam": {"translation": [float(v) for v in translation],
                               "quaternion_xyzw": [float(v) for v in quat]},
            })
        return {
            "rig": {
                "name": self.name,
                "frame_rate_hz": float(self.frame_rate_hz),
                "motor": {
                    "axis_point": [float(v) for v in self.axis_point],
                    "axis_direction": [float(v) for v in self.axis_direction],
                    "rate_deg_per_s": round(float(np.rad2deg(self.rate_rad_per_s)), 9),
                },
                "cameras": cams,
            }
        }

    def to_yaml(self) -> str:
        return yaml.dump(self.to_dict(), Dumper=_CalibrationDumper, sort_keys=False)

    def save(self, path: str | Path) -> None:
        atomic_write_text(path, self.to_yaml())

    @classmethod
    def load(cls, path: str | Path) -> "Rig":
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as exc:
            raise CalibrationError(f"{path}: cannot read rig calibration: {exc}") from exc
        return cls.from_yaml(text, source=str(path))

    @classmethod
    def from_yaml(cls, text: str, source: str = "<string>") -> "Rig":
        if len(text) > MAX_CALIBRATION_BYTES:
            raise CalibrationError(f"{source}: {len(text)} characters; a calibration has at most "
                                   f"{MAX_CALIBRATION_BYTES}")
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise CalibrationError(f"{source}: not valid YAML: {exc}") from exc
        except RecursionError as exc:
            raise CalibrationError(f"{source}: nested too deeply to be a calibration") from exc
        return cls.from_dict(data, source)

    @classmethod
    def from_dict(cls, data: Any, source: str = "<dict>") -> "Rig":
        reader = _FieldReader(source)
        root = reader.mapping(data, "")
        rig = reader.mapping(reader.get(root, "rig", ""), "rig")
        motor = reader.mapping(reader.get(rig, "motor", "rig"), "rig.motor")
        axis_point = reader.vector(reader.get(motor, "axis_point", "rig.motor"), "rig.motor.axis_point", 3)
        axis_direction = reader.vector(reader.get(motor, "axis_direction", "rig.motor"),
                                       "rig.motor.axis_direction", 3)
        if np.linalg.norm(axis_direction) < 1e-9:
            raise CalibrationError(f"{source}: field 'rig.motor.axis_direction' must not be the zero vector")
        if np.abs(axis_point).max() > MAX_TRANSLATION_M:
            raise CalibrationError(f"{source}: field 'rig.motor.axis_point' lies beyond {MAX_TRANSLATION_M:g} m")
        rate = reader.number(motor.get("rate_deg_per_s", 90.0), "rig.motor.rate_deg_per_s")
        if rate < 0:        # a turn the other way is the axis reversed; 0: no motor (a TUM import)
            raise CalibrationError(f"{source}: field 'rig.motor.rate_deg_per_s' must not be negative, got {rate!r} "
                                   "(reverse axis_direction for a turn the other way)")
        frame_rate = reader.number(rig.get("frame_rate_hz", 30.0), "rig.frame_rate_hz", positive=True)
        cam_list = reader.get(rig, "cameras", "rig")
        if not isinstance(cam_list, list) or not cam_list or len(cam_list) > MAX_CAMERAS:
            raise CalibrationError(f"{source}: field 'rig.cameras' must be a list of 1 to {MAX_CAMERAS} cameras")
        cameras = []
        for index, entry in enumerate(cam_list):
            where = f"rig.cameras[{index}]"
            cam = reader.mapping(entry, where)
            name = reader.get(cam, "name", where)
            if not isinstance(name, str) or not name.isidentifier():
                raise CalibrationError(f"{source}: field '{where}.name' must be an identifier, got {name!r}")
            where = f"rig.cameras[{name}]"
            width = reader.integer(reader.get(cam, "width", where), f"{where}.width", MAX_IMAGE_SIDE)
            height = reader.integer(reader.get(cam, "height", where), f"{where}.height", MAX_IMAGE_SIDE)
            K = reader.vector(reader.get(cam, "K", where), f"{where}.K", 9).reshape(3, 3)
            if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9:
                raise CalibrationError(f"{source}: field '{where}.K' needs fx, fy > 0 and K[2][2] = 1")
            if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[0, 1] != 0:
                raise CalibrationError(f"{source}: field '{where}.K' is not a pinhole matrix "
                                       "[fx, 0, cx, 0, fy, cy, 0, 0, 1] (no skew)")
            D = tuple(float(v) for v in reader.vector(cam.get("D", [0.0] * 5), f"{where}.D", None))
            depth_scale = reader.number(cam.get("depth_scale", 1000.0), f"{where}.depth_scale", positive=True)
            T_base_cam = reader.transform(reader.get(cam, "T_base_cam", where), f"{where}.T_base_cam")
            vignetting = tuple(float(v) for v in reader.vector(cam.get("vignetting", [0.0, 0.0]),
                                                               f"{where}.vignetting", 2))
            if not all(-5.0 <= v <= 5.0 for v in vignetting):
                raise CalibrationError(f"{source}: field '{where}.vignetting' must be two numbers within +-5")
            registration = tuple(float(v) for v in reader.vector(cam.get("depth_registration_px", [0.0, 0.0]),
                                                                 f"{where}.depth_registration_px", 2))
            if not all(abs(v) <= MAX_REGISTRATION_PX for v in registration):
                raise CalibrationError(f"{source}: field '{where}.depth_registration_px' must be two numbers "
                                       f"within +-{MAX_REGISTRATION_PX:g} pixels")
            time_offset = reader.number(cam.get("time_offset_s", 0.0), f"{where}.time_offset_s")
            if abs(time_offset) > MAX_TIME_OFFSET_S:
                raise CalibrationError(f"{source}: field '{where}.time_offset_s' must be within "
                                       f"+-{MAX_TIME_OFFSET_S:g} s")
            cameras.append(CameraModel(name, width, height, K, T_base_cam,
                                       str(cam.get("distortion_model", "plumb_bob")), D, depth_scale, vignetting,
                                       registration, time_offset))
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise CalibrationError(f"{source}: field 'rig.cameras' has duplicate names: {names}")
        return cls(tuple(cameras), axis_point, axis_direction / np.linalg.norm(axis_direction),
                   float(np.deg2rad(rate)), frame_rate, str(rig.get("name", "rig")))


class _CalibrationDumper(yaml.SafeDumper):
    """Lists of numbers on one line ([fx, 0, cx, ...]): a calibration stays readable."""


def _represent_list(dumper: yaml.SafeDumper, data: list):
    flow = all(isinstance(v, (int, float)) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_CalibrationDumper.add_representer(list, _represent_list)


class _FieldReader:
    """Validates calibration fields, raising errors that name the file and the field."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, field_name: str, problem: str) -> CalibrationError:
        return CalibrationError(f"{self.source}: field '{field_name}' {problem}")

    def mapping(self, value: Any, where: str) -> dict:
        if not isinstance(value, dict):
            raise self.fail(where or "<top level>", f"must be a mapping, got {type(value).__name__}")
        return value

    def get(self, mapping: dict, key: str, where: str) -> Any:
        if key not in mapping:
            raise self.fail(f"{where}.{key}" if where else key, "is missing")
        return mapping[key]

    def number(self, value: Any, where: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise self.fail(where, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(where, f"must be positive, got {value!r}")
        return float(value)

    def integer(self, value: Any, where: str, largest: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= largest:
            raise self.fail(where, f"must be an integer from 1 to {largest}, got {value!r}")
        return value

    def vector(self, value: Any, where: str, length: int | None) -> np.ndarray:
        if not isinstance(value, (list, tuple)):
            raise self.fail(where, f"must be a list of numbers, got {type(value).__name__}")
        if length is not None and len(value) != length:
            raise self.fail(where, f"must have {length} numbers, got {len(value)}")
        return np.array([self.number(v, where) for v in value], dtype=np.float64)

    def transform(self, value: Any, where: str) -> np.ndarray:
        """Either a 4x4 row-major list of 16 numbers or {translation, quaternion_xyzw}."""
        if isinstance(value, list):
            matrix = self.vector(value, where, 16).reshape(4, 4)
        else:
            value = self.mapping(value, where)
            translation = self.vector(self.get(value, "translation", where), f"{where}.translation", 3)
            quat = self.vector(self.get(value, "quaternion_xyzw", where), f"{where}.quaternion_xyzw", 4)
            if np.linalg.norm(quat) < 1e-9:
                raise self.fail(f"{where}.quaternion_xyzw", "must not be zero")
            matrix = pose_to_transform(translation, quat)
        rot = matrix[:3, :3]
        if np.abs(matrix[:3, 3]).max() > MAX_TRANSLATION_M:
            raise self.fail(where, f"translation beyond {MAX_TRANSLATION_M} m")
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-5) or np.linalg.det(rot) < 0 \
                or not np.allclose(matrix[3], [0, 0, 0, 1]):
            raise self.fail(where, "must be a rigid transform (orthonormal rotation, last row 0 0 0 1)")
        return matrix


DEFAULT_CAMERA_SPACING_M = 0.10
DEFAULT_CAMERA_PITCH_DEG = 35.0
DEFAULT_CAMERA_ARM_M = 0.08


def default_rig(width: int = 320, height: int = 240, spacing: float = DEFAULT_CAMERA_SPACING_M,
                pitch_deg: float = DEFAULT_CAMERA_PITCH_DEG, arm: float = DEFAULT_CAMERA_ARM_M) -> Rig:
    """The simulated rig, after the paper's: three cameras on a mast, pitched so neighbours overlap.

    The cameras sit 8 cm (`arm`) in front of the motor axis (so a turn also translates them) and
    10 cm (`spacing`) apart vertically; up and down are pitched by +-35 degrees (`pitch_deg`),
    about two thirds of the vertical field of view, which leaves an overlap band with the middle
    camera. ICL-NUIM-like intrinsics (f = 481 px at 640x480), scaled to the requested size.
    """
    K = np.array([[481.2 * width / 640.0, 0.0, (width - 1) / 2.0],
                  [0.0, 481.2 * height / 480.0, (height - 1) / 2.0],
                  [0.0, 0.0, 1.0]])
    cameras = []
    for name, camera_pitch_deg, height_m in zip(DEFAULT_CAMERA_NAMES, (pitch_deg, 0.0, -pitch_deg),
                                                (spacing, 0.0, -spacing)):
        pitch = np.deg2rad(camera_pitch_deg)
        forward = np.array([np.cos(pitch), 0.0, np.sin(pitch)])
        rot = look_at_rotation(forward, np.array([0.0, 0.0, 1.0]))
        T = np.eye(4)
        T[:3, :3] = rot
        T[:3, 3] = [arm, 0.0, height_m]
        cameras.append(CameraModel(name, width, height, K.copy(), T))
    return Rig(tuple(cameras), np.zeros(3), np.array([0.0, 0.0, 1.0]), np.deg2rad(90.0), 30.0, "sim-rig")

