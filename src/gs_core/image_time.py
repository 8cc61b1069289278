"""Each image at the rig pose of its own stamp.

A frame's pose is the rig's at the frame stamp (the reference camera's colour image). A
camera that exposed dt later saw the head turned further about the motor axis, by the
encoder's angle at its stamp minus the angle at the frame's. Rotations about one line
commute, so that camera's pose is

    T_world_rig * Rot(axis, delta) * T_base_cam

which is the frame's pose with the camera's extrinsic turned by delta: every render,
residual and back-projection that reads a view's camera then works at the image's time.
At the paper's 45 degrees/s a 16 ms offset is 0.72 degrees, 2.5 cm at 2 m.

A depth image exposed apart from its colour image, or registered off it (the calibration's
`depth_registration_px`), is moved once, on arrival, to the colour image's view (its points
reprojected), so a camera has one pose per frame.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from .frames import CameraImage, ImageTime, RigFrameData
from .geometry import back_project, invert
from .rig import CameraModel, Rig

EDGE_RATIO = 0.05      # four depths further apart than this, relative, straddle an edge


def motor_turn(rig: Rig, frame: RigFrameData, time: ImageTime | None) -> float:
    """The head's turn (rad) from the frame's stamp to `time`: from the encoder where both
    angles are known, else at the calibration's nominal rate."""
    if time is None or time.stamp == frame.timestamp:
        return 0.0
    if np.isfinite(time.motor_angle) and np.isfinite(frame.motor_angle):
        return float(time.motor_angle - frame.motor_angle)
    return float(rig.rate_rad_per_s * (time.stamp - frame.timestamp))


def image_camera(rig: Rig, frame: RigFrameData, name: str) -> CameraModel:
    """Camera `name` as it stood when its colour image was exposed, relative to the frame's rig pose."""
    camera = rig.camera(name)
    image = frame.images.get(name)
    turn = motor_turn(rig, frame, None if image is None else image.color_time)
    if turn == 0.0:
        return camera
    return dataclasses.replace(camera, T_base_cam=rig.motor_transform(turn) @ camera.T_base_cam)


def register_depth(depth: np.ndarray, camera: CameraModel) -> np.ndarray:
    """The depth image on the colour image's pixels, from the calibration's pixel offset
    (sampled across one surface, nearest at edges: see _sample)."""
    dx, dy = camera.depth_registration_px
    v, u = np.mgrid[0:depth.shape[0], 0:depth.shape[1]].reshape(2, -1).astype(np.float64)
    clean = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    return _sample(clean, u + dx, v + dy, EDGE_RATIO).reshape(depth.shape).astype(np.float32)


def depth_in_color_view(rig: Rig, frame: RigFrameData) -> RigFrameData:
    """The frame with every depth image moved to its colour image's view: to the pose of the
    colour stamp and through the calibrated registration. Images already moved are kept, so
    a frame may pass through this more than once."""
    moved = {}
    for name, image in frame.images.items():
        if image.depth_in_color_view:
            continue
        camera = rig.camera(name)
        turn = motor_turn(rig, frame, image.depth_time) - motor_turn(rig, frame, image.color_time)
        depth = register_depth(image.depth, camera) if any(camera.depth_registration_px) else image.depth
        if turn != 0.0:
            T_color_depth = invert(camera.T_base_cam) @ rig.motor_transform(turn) @ camera.T_base_cam
            depth = reproject_depth(depth, camera, T_color_depth)
        moved[name] = dataclasses.replace(image, depth=depth, depth_time=image.color_time, depth_in_color_view=True)
    if not moved:
        return frame
    return dataclasses.replace(frame, images={**frame.images, **moved})


def reproject_depth(depth: np.ndarray, camera: CameraModel, T_target_source: np.ndarray,
                    edge_ratio: float = EDGE_RATIO) -> np.ndarray:
    """A depth image seen from another pose of the same camera. Each reading is first moved
    to its nearest target pixel (the nearest surface kept where two land on one); then each
    target pixel looks its own ray up in the source image, bilinearly where the four
    neighbours lie on one surface (within `edge_ratio`), else at the nearest: rounding alone
    would tilt every slanted surface by half a pixel. Pixels nothing lands on are missing (0)."""
    height, width = depth.shape
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    first_guess = _splat(depth, camera, T_target_source)
    v, u = np.nonzero(first_guess > 0)
    K_inv_rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(len(u))], axis=1)
    T_source_target = invert(T_target_source)
    in_source = (K_inv_rays * first_guess[v, u][:, None]) @ T_source_target[:3, :3].T + T_source_target[:3, 3]
    us = in_source[:, 0] / in_source[:, 2] * camera.fx + camera.cx
    vs = in_source[:, 1] / in_source[:, 2] * camera.fy + camera.cy
    z_source = _sample(depth, us, vs, edge_ratio)
    ok = z_source > 0
    rays_source = np.stack([(us - camera.cx) / camera.fx, (vs - camera.cy) / camera.fy, np.ones(len(us))], axis=1)
    moved = (rays_source[ok] * z_source[ok][:, None]) @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    out = np.zeros((height, width), dtype=np.float32)
    out[v[ok], u[ok]] = moved[:, 2]
    return out


def _splat(depth: np.ndarray, camera: CameraModel, T_target_source: np.ndarray) -> np.ndarray:
    height, width = depth.shape
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    points = back_project(camera, u, v, z)
    points = points @ T_target_source[:3, :3].T + T_target_source[:3, 3]
    points = points[points[:, 2] > 1e-6]
    z_new = points[:, 2]
    u_new = np.rint(points[:, 0] / z_new * camera.fx + camera.cx).astype(np.int64)
    v_new = np.rint(points[:, 1] / z_new * camera.fy + camera.cy).astype(np.int64)
    inside = (u_new >= 0) & (u_new < width) & (v_new >= 0) & (v_new < height)
    pixel, z_new = v_new[inside] * width + u_new[inside], z_new[inside]
    order = np.lexsort((z_new, pixel))
    pixel, z_new = pixel[order], z_new[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    out = np.zeros(height * width)
    out[pixel[first]] = z_new[first]
    return out.reshape(height, width)


def _sample(depth: np.ndarray, u: np.ndarray, v: np.ndarray, edge_ratio: float) -> np.ndarray:
    """Depth at sub-pixel (u, v): bilinear across one surface, else the nearest reading; 0 outside."""
    height, width = depth.shape
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    inside = (u0 >= 0) & (v0 >= 0) & (u0 + 1 < width) & (v0 + 1 < height)
    out = np.zeros(len(u))
    u0, v0, fu, fv = u0[inside], v0[inside], u[inside] - u0[inside], v[inside] - v0[inside]
    corners = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], axis=1)
    weights = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], axis=1)
    valid = corners > 0
    spread = np.where(valid, corners, -np.inf).max(1) - np.where(valid, corners, np.inf).min(1)
    smooth = valid.all(1) & (spread <= edge_ratio * corners.mean(1))
    nearest = corners[np.arange(len(corners)), weights.argmax(1)]
    out[inside] = np.where(smooth, (corners * weights).sum(1), nearest)
    return out


def image_times(image: CameraImage, frame: RigFrameData) -> tuple[ImageTime, ImageTime]:
    """(colour, depth) times of an image, the frame's own where it has none."""
    own = ImageTime(frame.timestamp, frame.motor_angle)
    return image.color_time or own, image.depth_time or own
