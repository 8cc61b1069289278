"""The on-disk sequence format: TUM RGB-D conventions, one folder per camera.

    <seq>/rig.yaml                      rig calibration (see rig.py)
    <seq>/motor.txt                     timestamp angle_rad         (encoder readings)
    <seq>/groundtruth.txt               timestamp tx ty tz qx qy qz qw   (rig pose, world <- rig; optional)
    <seq>/odometry.txt                  timestamp tx ty tz qx qy qz qw   (the mount's pose from the base
                                        odometry during the turn, odom <- base; optional, one line)
    <seq>/<camera>/rgb/<ts>.png         8-bit colour
    <seq>/<camera>/depth/<ts>.png       16-bit depth in units of the camera's depth_scale per metre
    <seq>/<camera>/rgb.txt, depth.txt   timestamp filename         (TUM lists)
    <seq>/<camera>/groundtruth.txt      timestamp tx ty tz qx qy qz qw   (camera to world; optional)

A plain TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt at the top, no rig.yaml)
reads as a one-camera rig with no motor: see `import_tum`.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from . import image_files
from .durable import atomic_write_text
from .frames import CameraImage, ImageTime, RigFrameData
from .geometry import invert, pose_to_transform, transform_to_pose
from .rig import MAX_IMAGE_SIDE, MIDDLE_CAMERA, CalibrationError, CameraModel, Rig

RIG_FILE = "rig.yaml"
MOTOR_FILE = "motor.txt"
GROUNDTRUTH_FILE = "groundtruth.txt"
ODOMETRY_FILE = "odometry.txt"
TUM_DEFAULT_K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
TUM_DEPTH_SCALE = 5000.0
# A listed image further than this from its frame's stamp is not of that frame.
# An uncompressed 8192 x 8192 RGB image with room to spare: a larger file is no image of ours.
MAX_IMAGE_FILE_BYTES = 3 * MAX_IMAGE_SIDE * MAX_IMAGE_SIDE + (1 << 20)
MAX_IMAGE_OFFSET_S = 0.5
UNIT_QUATERNION_TOLERANCE = 1e-2


class DatasetError(ValueError):
    """A sequence folder that cannot be read; the message names the offending file."""


def format_timestamp(timestamp: float) -> str:
    return f"{timestamp:.6f}"


# --- TUM text files --------------------------------------------------------------------
def read_list(path: Path, columns: int) -> list[tuple[float, list[str]]]:
    """Rows of a TUM-style list: '#' comments skipped, first column a timestamp."""
    if not path.exists():
        raise DatasetError(f"{path}: missing")
    rows = []
    for line_number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        if len(fields) != columns:
            raise DatasetError(f"{path}:{line_number}: expected {columns} columns, got {len(fields)}")
        try:
            timestamp = float(fields[0])
        except ValueError as exc:
            raise DatasetError(f"{path}:{line_number}: bad timestamp {fields[0]!r}") from exc
        rows.append((timestamp, fields[1:]))
    return rows


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory: (timestamps N, poses N x 4 x 4). Each pose must be finite with a
    unit quaternion (to the 4 decimals a TUM file may keep): a NaN or zero quaternion would
    otherwise become a pose, and the first pose anchors a run."""
    rows = read_list(Path(path), 8)
    stamps = np.array([r[0] for r in rows])
    try:
        values = np.array([[float(v) for v in r[1]] for r in rows], dtype=np.float64).reshape(len(rows), 7)
    except ValueError as exc:
        raise DatasetError(f"{path}: non-numeric pose: {exc}") from exc
    for index, row in enumerate(values):
        if not (np.isfinite(row).all() and np.isfinite(stamps[index])):
            raise DatasetError(f"{path}: pose {index} (stamp {stamps[index]}) is not finite")
        if abs(np.linalg.norm(row[3:]) - 1.0) > UNIT_QUATERNION_TOLERANCE:
            raise DatasetError(f"{path}: pose {index} (stamp {stamps[index]}) has a quaternion of norm "
                               f"{np.linalg.norm(row[3:]):.4g}, not a rotation")
    poses = np.stack([pose_to_transform(row[:3], row[3:]) for row in values]) if rows else np.zeros((0, 4, 4))
    return stamps, poses


def write_trajectory(path: Path, timestamps, poses) -> None:
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for stamp, pose in zip(timestamps, poses):
        t, q = transform_to_pose(np.asarray(pose))
        lines.append(f"{format_timestamp(stamp)} " + " ".join(f"{v:.9f}" for v in (*t, *q)))
    atomic_write_text(path, "\n".join(lines) + "\n")


# --- images ------------------------------------------------------------------------------
def _read_image(path: Path, flags: int, what: str) -> np.ndarray:
    try:
        return image_files.decode(image_files.read_regular_file(path, MAX_IMAGE_FILE_BYTES), flags, MAX_IMAGE_SIDE)
    except image_files.ImageFileError as exc:
        raise DatasetError(f"{path}: unreadable {what}: {exc}") from exc


def read_rgb(path: Path) -> np.ndarray:
    image = _read_image(path, cv2.IMREAD_COLOR, "colour image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, depth_scale: float) -> np.ndarray:
    raw = _read_image(path, cv2.IMREAD_UNCHANGED, "depth image")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DatasetError(f"{path}: depth must be a single-channel 16-bit PNG, got {raw.dtype} {raw.shape}")
    return raw.astype(np.float32) / np.float32(depth_scale)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise DatasetError(f"{path}: cannot write")


def depth_to_png_units(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres to 16-bit units; missing (0, NaN) and out-of-range readings become 0."""
    scaled = np.nan_to_num(depth_m.astype(np.float64) * depth_scale, nan=0.0, posinf=0.0, neginf=0.0)
    scaled[(scaled < 0) | (scaled > 65535)] = 0.0
    return np.round(scaled).astype(np.uint16)


def write_depth(path: Path, depth_m: np.ndarray, depth_scale: float) -> None:
    if not cv2.imwrite(str(path), depth_to_png_units(depth_m, depth_scale)):
        raise DatasetError(f"{path}: cannot write")


# --- writing ------------------------------------------------------------------------------
class DatasetWriter:
    """Writes a rig sequence frame by frame; `close()` writes the lists."""

    def __init__(self, root: str | Path, rig: Rig, T_odom_base: np.ndarray | None = None):
        self.root = Path(root)
        self.rig = rig
        self.T_odom_base = T_odom_base
        self.root.mkdir(parents=True, exist_ok=True)
        rig.save(self.root / RIG_FILE)
        for cam in rig.cameras:
            (self.root / cam.name / "rgb").mkdir(parents=True, exist_ok=True)
            (self.root / cam.name / "depth").mkdir(parents=True, exist_ok=True)
        self._stamps: list[float] = []
        self._angles: list[float] = []
        self._gt_rig: list[np.ndarray] = []
        # (camera, kind) -> each frame's image stamp: free-running cameras' own times
        self._image_stamps: dict[tuple[str, str], list[float]] = {
            (cam.name, kind): [] for cam in rig.cameras for kind in ("rgb", "depth")}

    def write(self, frame: RigFrameData) -> None:
        name = format_timestamp(frame.timestamp) + ".png"
        for cam in self.rig.cameras:
            if cam.name not in frame.images:
                raise DatasetError(f"frame {frame.index}: no image from camera {cam.name!r}")
            image = frame.images[cam.name]
            write_rgb(self.root / cam.name / "rgb" / name, image.rgb)
            write_depth(self.root / cam.name / "depth" / name, image.depth, cam.depth_scale)
            for kind, time in (("rgb", image.color_time), ("depth", image.depth_time)):
                self._image_stamps[(cam.name, kind)].append(frame.timestamp if time is None else time.stamp)
        self._stamps.append(frame.timestamp)
        self._angles.append(frame.motor_angle)
        if frame.T_world_rig_gt is not None:
            self._gt_rig.append(frame.T_world_rig_gt)

    def close(self) -> None:
        stamps = [format_timestamp(t) for t in self._stamps]
        for cam in self.rig.cameras:
            folder = self.root / cam.name
            for kind in ("rgb", "depth"):
                lines = [f"# timestamp filename ({kind} of camera {cam.name})"]
                lines += [f"{format_timestamp(t)} {kind}/{s}.png"
                          for t, s in zip(self._image_stamps[(cam.name, kind)], stamps)]
                (folder / f"{kind}.txt").write_text("\n".join(lines) + "\n")
            if len(self._gt_rig) == len(self._stamps):
                write_trajectory(folder / GROUNDTRUTH_FILE, self._stamps,
                                 [T @ cam.T_base_cam for T in self._gt_rig])
        lines = ["# timestamp motor_angle_rad"] + [f"{s} {a:.9f}" for s, a in zip(stamps, self._angles)]
        (self.root / MOTOR_FILE).write_text("\n".join(lines) + "\n")
        if self._gt_rig and len(self._gt_rig) == len(self._stamps):
            write_trajectory(self.root / GROUNDTRUTH_FILE, self._stamps, self._gt_rig)
        if self.T_odom_base is not None and self._stamps:
            write_trajectory(self.root / ODOMETRY_FILE, self._stamps[:1], [self.T_odom_base])

    def __enter__(self) -> "DatasetWriter":
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()


# --- reading ------------------------------------------------------------------------------
@dataclass
class _CameraFiles:
    model: CameraModel
    rgb: list[Path]
    depth: list[Path]
    rgb_stamps: np.ndarray
    depth_stamps: np.ndarray


class Dataset:
    """A rig sequence folder, checked up front: missing files and mismatched counts are
    reported before the first frame is read."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a folder")
        rig_path = self.root / RIG_FILE
        if not rig_path.exists():
            raise DatasetError(f"{rig_path}: missing (a plain TUM sequence? use import_tum)")
        try:
            self.rig = Rig.load(rig_path)
        except CalibrationError as exc:
            raise DatasetError(str(exc)) from exc
        distorted = [cam.name for cam in self.rig.cameras if any(cam.D)]
        if distorted:       # a dataset's images are taken as pinhole: D would be silently ignored
            raise DatasetError(f"{rig_path}: camera(s) {', '.join(distorted)} have lens distortion D, which a "
                               "dataset's images must not have: undistort them (rigsplat bag convert does, from "
                               "a bag) or set D to zeros")
        self.cameras: dict[str, _CameraFiles] = {}
        rows = {}
        for cam in self.rig.cameras:
            folder = self.root / cam.name
            rows[cam.name] = read_list(folder / "rgb.txt", 2), read_list(folder / "depth.txt", 2)
        # A frame's stamp is the reference camera's colour stamp; the others' images are
        # its by position in their lists, each with its own stamp (free-running cameras).
        reference = self.rig.middle_camera
        self.timestamps = np.array([r[0] for r in rows[reference][0]])
        for cam in self.rig.cameras:
            folder = self.root / cam.name
            rgb_rows, depth_rows = rows[cam.name]
            for kind, kind_rows in (("rgb", rgb_rows), ("depth", depth_rows)):
                stamps = np.array([r[0] for r in kind_rows])
                if len(stamps) != len(self.timestamps) or \
                        (len(stamps) and np.abs(stamps - self.timestamps).max() > MAX_IMAGE_OFFSET_S):
                    raise DatasetError(f"{folder / (kind + '.txt')}: {len(stamps)} images whose stamps are not "
                                       f"within {MAX_IMAGE_OFFSET_S} s of camera {reference}'s "
                                       f"{len(self.timestamps)} colour stamps")
            files = _CameraFiles(cam, [folder / r[1][0] for r in rgb_rows], [folder / r[1][0] for r in depth_rows],
                                 np.array([r[0] for r in rgb_rows]), np.array([r[0] for r in depth_rows]))
            for path in files.rgb + files.depth:
                if not path.exists():
                    raise DatasetError(f"{path}: missing (listed in {folder})")
            self.cameras[cam.name] = files
        self.motor_angles = self._read_motor()
        self.ground_truth = self._read_ground_truth()
        self.T_odom_base = self._read_odometry()

    def _read_odometry(self) -> np.ndarray | None:
        path = self.root / ODOMETRY_FILE
        if not path.exists():
            return None
        _, poses = read_trajectory(path)
        if len(poses) != 1:
            raise DatasetError(f"{path}: {len(poses)} poses; the base stands still during a turn, so it holds one")
        return poses[0]

    def _read_motor(self) -> np.ndarray:
        path = self.root / MOTOR_FILE
        if not path.exists():
            return np.zeros(len(self))
        rows = read_list(path, 2)
        if len(rows) != len(self):
            raise DatasetError(f"{path}: {len(rows)} readings for {len(self)} frames")
        return np.array([float(r[1][0]) for r in rows])

    def _read_ground_truth(self) -> np.ndarray | None:
        path = self.root / GROUNDTRUTH_FILE
        if not path.exists():
            return None
        stamps, poses = read_trajectory(path)
        if len(stamps) != len(self):
            raise DatasetError(f"{path}: {len(stamps)} poses for {len(self)} frames")
        return poses

    def __len__(self) -> int:
        return len(self.timestamps)

    def frame(self, index: int) -> RigFrameData:
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} outside 0..{len(self) - 1}")
        images = {}
        for name, files in self.cameras.items():
            images[name] = CameraImage(read_rgb(files.rgb[index]),
                                       read_depth(files.depth[index], files.model.depth_scale),
                                       self._image_time(files.rgb_stamps[index], index),
                                       self._image_time(files.depth_stamps[index], index))
            if images[name].rgb.shape[:2] != (files.model.height, files.model.width):
                raise DatasetError(f"{files.rgb[index]}: size {images[name].rgb.shape[1]}x"
                                   f"{images[name].rgb.shape[0]} differs from rig.yaml's "
                                   f"{files.model.width}x{files.model.height}")
        gt = None if self.ground_truth is None else self.ground_truth[index]
        return RigFrameData(index, float(self.timestamps[index]), float(self.motor_angles[index]), images, gt)

    def _image_time(self, stamp: float, index: int) -> ImageTime | None:
        """An image's own time, None where it is its frame's; the encoder's angle at it is
        interpolated between the frames' readings (extrapolated past the ends)."""
        frame_stamp = float(self.timestamps[index])
        if abs(stamp - frame_stamp) < 1e-7:
            return None
        stamps, angles = self.timestamps, self.motor_angles
        if len(stamps) < 2:
            return ImageTime(float(stamp), float("nan"))
        k = int(np.clip(np.searchsorted(stamps, stamp) - 1, 0, len(stamps) - 2))
        t0, t1 = stamps[k], stamps[k + 1]
        angle = angles[k] + (angles[k + 1] - angles[k]) * (stamp - t0) / (t1 - t0) if t1 > t0 else float("nan")
        return ImageTime(float(stamp), float(angle))

    def __iter__(self) -> Iterator[RigFrameData]:
        for index in range(len(self)):
            yield self.frame(index)


def _associate(reference: list[float], others: list[float], max_difference: float) -> list[int | None]:
    """For each reference stamp, the index of the nearest other stamp within the tolerance."""
    matches: list[int | None] = []
    for stamp in reference:
        position = bisect.bisect_left(others, stamp)
        candidates = [i for i in (position - 1, position) if 0 <= i < len(others)]
        best = min(candidates, key=lambda i: abs(others[i] - stamp), default=None)
        matches.append(best if best is not None and abs(others[best] - stamp) <= max_difference else None)
    return matches


def import_tum(tum_root: str | Path, out_root: str | Path, K: np.ndarray = TUM_DEFAULT_K,
               depth_scale: float = TUM_DEPTH_SCALE, camera_name: str = MIDDLE_CAMERA,
               max_difference: float = 0.02) -> Dataset:
    """Convert a plain TUM RGB-D sequence into a one-camera rig sequence (no motor).

    Colour and depth (and ground truth, when present) are associated by nearest timestamp,
    as TUM's associate.py does; frames without a partner are left out.
    """
    tum_root, out_root = Path(tum_root), Path(out_root)
    rgb_rows = read_list(tum_root / "rgb.txt", 2)
    depth_rows = read_list(tum_root / "depth.txt", 2)
    depth_stamps = [r[0] for r in depth_rows]
    depth_match = _associate([r[0] for r in rgb_rows], depth_stamps, max_difference)
    gt_path = tum_root / GROUNDTRUTH_FILE
    gt_stamps, gt_poses = read_trajectory(gt_path) if gt_path.exists() else (np.zeros(0), None)
    first = read_rgb(tum_root / rgb_rows[0][1][0])
    height, width = first.shape[:2]
    camera = CameraModel(camera_name, width, height, np.asarray(K, dtype=np.float64), np.eye(4),
                         depth_scale=depth_scale)
    rig = Rig((camera,), rate_rad_per_s=0.0, name=f"tum-{tum_root.name}")
    gt_match = _associate([r[0] for r in rgb_rows], list(gt_stamps), max_difference) if gt_poses is not None \
        else [None] * len(rgb_rows)
    frames = [(i, d, g) for i, (d, g) in enumerate(zip(depth_match, gt_match))
              if d is not None and (gt_poses is None or g is not None)]
    if not frames:
        raise DatasetError(f"{tum_root}: no colour frame has a depth frame within {max_difference} s")
    with DatasetWriter(out_root, rig) as writer:
        for index, (rgb_index, depth_index, gt_index) in enumerate(frames):
            raw_depth = cv2.imread(str(tum_root / depth_rows[depth_index][1][0]), cv2.IMREAD_UNCHANGED)
            if raw_depth is None:
                raise DatasetError(f"{tum_root / depth_rows[depth_index][1][0]}: unreadable depth image")
            gt = None if gt_index is None else gt_poses[gt_index] @ invert(camera.T_base_cam)
            writer.write(RigFrameData(index, rgb_rows[rgb_index][0], 0.0,
                                      {camera_name: CameraImage(read_rgb(tum_root / rgb_rows[rgb_index][1][0]),
                                                                raw_depth.astype(np.float32) / depth_scale)},
                                      gt))
    return Dataset(out_root)
