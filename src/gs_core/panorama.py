"""An equirectangular 360-degree panorama of the map from a station's centre, colour and range.

The map is rendered into the six faces of a cube about the centre (pinhole cameras a little
wider than 90 degrees, so that every direction falls inside a face) and resampled into
longitude and latitude. The panorama's frame is level: up is the motor axis, the middle
column looks where the station's middle camera looked at its first frame, longitude grows
to the right (turning clockwise seen from above), the top row looks straight up. Its depth
is the range along each ray (metres; 0 where the map holds nothing).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .geometry import back_project, invert, make_transform
from .raster import render
from .rig import CameraModel, Rig

FACE_FOV_DEG = 100.0           # wider than 90: the resampling's neighbours stay inside a face


@dataclass
class Panorama:
    rgb: np.ndarray                 # (H, 2H, 3) uint8
    range_m: np.ndarray             # (H, 2H) float32, 0 = nothing there
    T_world_panorama: np.ndarray    # x: the middle column, z: up (the motor axis)


def station_centre(rig: Rig, T_world_rig: np.ndarray, motor_angle: float) -> np.ndarray:
    """T_world_panorama for a station: on the motor axis at the middle camera's height,
    level, facing where the middle camera faces (seen from above)."""
    T_world_base = rig.base_pose(T_world_rig, motor_angle)
    up = T_world_base[:3, :3] @ (rig.axis_direction / np.linalg.norm(rig.axis_direction))
    axis_point = T_world_base[:3, :3] @ rig.axis_point + T_world_base[:3, 3]
    T_world_mid = T_world_rig @ rig.camera(rig.middle_camera).T_base_cam
    centre = axis_point + up * float(up @ (T_world_mid[:3, 3] - axis_point))
    forward = T_world_mid[:3, 2] - up * float(up @ T_world_mid[:3, 2])
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    return make_transform(np.stack([forward, left, up], axis=1), centre)


def equirect_directions(height: int, width: int) -> np.ndarray:
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    longitude = (u / width - 0.5) * 2 * math.pi            # 0 at the middle column, right positive
    latitude = (0.5 - v / height) * math.pi                # +pi/2 at the top row
    return np.stack([np.cos(latitude) * np.cos(longitude), -np.cos(latitude) * np.sin(longitude),
                     np.sin(latitude)], axis=-1)


def _faces(size: int) -> list[tuple[CameraModel, np.ndarray]]:
    """Six pinhole cameras (optical frame: z forward, x right, y down) in the panorama frame."""
    f = (size / 2) / math.tan(math.radians(FACE_FOV_DEG) / 2)
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    looks = {"front": (1, 0, 0), "back": (-1, 0, 0), "left": (0, 1, 0), "right": (0, -1, 0),
             "up": (0, 0, 1), "down": (0, 0, -1)}
    faces = []
    for name, forward in looks.items():
        z = np.asarray(forward, dtype=np.float64)
        down = np.array([0.0, 0.0, -1.0]) if abs(z[2]) < 0.5 else np.array([-1.0, 0.0, 0.0]) * z[2]
        x = np.cross(down, z)
        R = np.stack([x, down, z], axis=1)
        faces.append((CameraModel(f"panorama_{name}", size, size, K, make_transform(R, np.zeros(3))), R))
    return faces


def render_panorama(gmap, T_world_panorama: np.ndarray, height: int = 512, backend: str = "auto") -> Panorama:
    width = 2 * height
    size = max(64, int(round(height * 0.6)))
    faces = _faces(size)
    with torch.no_grad():
        outputs = render(gmap, [camera for camera, _ in faces], T_world_panorama, backend=backend)
    directions = equirect_directions(height, width)
    best = np.argmax(np.stack([directions @ R[:, 2] for _, R in faces]), axis=0)
    rgb = np.zeros((height, width, 3), np.float32)
    range_m = np.zeros((height, width), np.float32)
    for k, ((camera, R), out) in enumerate(zip(faces, outputs)):
        chosen = best == k
        local = directions @ R                            # rays in the face's optical frame
        ahead = np.where(chosen, local[..., 2], 1.0)      # only the chosen rays are used
        u = (camera.fx * local[..., 0] / ahead + camera.cx).astype(np.float32)
        v = (camera.fy * local[..., 1] / ahead + camera.cy).astype(np.float32)
        silhouette = out.silhouette.cpu().numpy()
        covered = silhouette > 0.5
        colour = np.where(covered[..., None], out.color.cpu().numpy() / np.maximum(silhouette, 1e-6)[..., None], 0)
        z = np.where(covered, out.depth.cpu().numpy() / np.maximum(silhouette, 1e-6), 0).astype(np.float32)
        sampled = cv2.remap(colour.astype(np.float32), u, v, cv2.INTER_LINEAR)
        depth = cv2.remap(z, u, v, cv2.INTER_NEAREST)
        rgb[chosen] = sampled[chosen]
        range_m[chosen] = depth[chosen] / ahead[chosen]   # z along the face's axis -> range along the ray
    return Panorama((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8), range_m, np.asarray(T_world_panorama))


def write_panorama(panorama: Panorama, stem) -> list[str]:
    """<stem>.png (colour) and <stem>_range.png (16-bit millimetres); the file names."""
    cv2.imwrite(f"{stem}.png", cv2.cvtColor(panorama.rgb, cv2.COLOR_RGB2BGR))
    millimetres = np.clip(np.round(panorama.range_m * 1000), 0, 65535).astype(np.uint16)
    cv2.imwrite(f"{stem}_range.png", millimetres)
    return [f"{stem}.png", f"{stem}_range.png"]


def panorama_psnr(panorama: Panorama, rig: Rig, frames, poses: dict[int, np.ndarray], camera: str,
                  tolerance: float = 0.05) -> float:
    """PSNR (dB) of the frames' `camera` images against the panorama, each pixel compared
    with the panorama's colour along the ray to the point its depth measured, where the
    panorama's range agrees with that point's (within `tolerance`; elsewhere the centre sees
    something else, the parallax of the camera's offset from the centre)."""
    height, width = panorama.range_m.shape
    T_panorama_world = invert(panorama.T_world_panorama)
    errors = []
    for frame in frames:
        cam, image = rig.camera(camera), frame.images[camera]
        depth = np.nan_to_num(np.asarray(image.depth, dtype=np.float64))
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        T = T_panorama_world @ poses[frame.index] @ cam.T_base_cam
        points = back_project(cam, u, v, z) @ T[:3, :3].T + T[:3, 3]
        distance = np.linalg.norm(points, axis=1)
        longitude = np.arctan2(-points[:, 1], points[:, 0])
        latitude = np.arcsin(np.clip(points[:, 2] / np.maximum(distance, 1e-9), -1, 1))
        pu = np.clip(((longitude / (2 * math.pi) + 0.5) * width).astype(int), 0, width - 1)
        pv = np.clip(((0.5 - latitude / math.pi) * height).astype(int), 0, height - 1)
        seen = panorama.range_m[pv, pu]
        same = (seen > 0) & (np.abs(seen - distance) <= tolerance * distance)
        observed = np.asarray(image.rgb, dtype=np.float64)[v[same], u[same]] / 255.0
        errors.append(((observed - panorama.rgb[pv[same], pu[same]] / 255.0) ** 2).ravel())
    errors = np.concatenate(errors) if errors else np.zeros(0)
    return float(-10 * np.log10(max(errors.mean(), 1e-12))) if errors.size else float("nan")


def station_panorama(builder, station: int, indices: list[int], out_dir) -> dict:
    """Station `station`'s panorama from its centre (its first frame's mount; `indices`, its
    frames in order) in `builder`'s map, written to out_dir/panorama_station_<k>*.png and
    scored against the station's keyframes: the station report's fields."""
    first = indices[0]
    T_world_panorama = station_centre(builder.rig, builder.poses[first], builder.motor_angles[first])
    panorama = render_panorama(builder.map, T_world_panorama, builder.config.stations.panorama_height,
                               builder.config.backend)
    names = write_panorama(panorama, Path(out_dir) / f"panorama_station_{station}")
    own = set(indices)
    keyframes = [stored.frame for stored in builder.keyframes.keyframes if stored.index in own]
    return {"panorama": [Path(name).name for name in names], "T_world_panorama": T_world_panorama.round(6).tolist(),
            "panorama_psnr_db_keyframes": round(panorama_psnr(panorama, builder.rig, keyframes, builder.poses,
                                                              builder.keyframes.middle), 2)}
