"""Rigid-body helpers on 4x4 homogeneous matrices (numpy, float64).

Quaternions are (x, y, z, w), the order of TUM trajectories and ROS messages.
"""
from __future__ import annotations

import numpy as np


def back_project(camera, u: np.ndarray, v: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) points in the camera's optical frame of pixels (u, v) at depth z (a pinhole
    `camera`: fx, fy, cx, cy; pixel centres at integer coordinates)."""
    return np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], axis=1)


def depth_points(camera, depth: np.ndarray, T_world_cam: np.ndarray, stride: int = 1) -> np.ndarray:
    """(N, 3) world points of a depth image's valid pixels (finite, > 0) on a grid of every
    `stride`-th row and column."""
    grid = depth[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(grid) & (grid > 0))
    local = back_project(camera, u * stride, v * stride, grid[v, u].astype(np.float64))
    return local @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]


def pixels_of(camera, T_world_cam: np.ndarray, points_world: np.ndarray,
              near: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(column, row, depth, inside) of world points in a camera: the pixel each lands in
    (rounded to the nearest; meaningful where inside), its depth along the optical axis, and
    whether it lies further ahead than `near` and inside the image."""
    T_cam_world = invert(T_world_cam)
    local = points_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = local[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(camera.fx * local[:, 0] / z + camera.cx)
        v = np.round(camera.fy * local[:, 1] / z + camera.cy)
    inside = (z > near) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    return np.where(inside, u, 0).astype(int), np.where(inside, v, 0).astype(int), z, inside


def rotation_about_axis(direction: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: 3x3 rotation by `angle` (rad) about the unit `direction`."""
    axis = np.asarray(direction, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * (skew @ skew)


def rotation_about_line(point: np.ndarray, direction: np.ndarray, angle: float) -> np.ndarray:
    """4x4 rotation by `angle` about the line through `point` with `direction`."""
    rot = rotation_about_axis(direction, angle)
    transform = np.eye(4)
    transform[:3, :3] = rot
    point = np.asarray(point, dtype=np.float64)
    transform[:3, 3] = point - rot @ point
    return transform


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, :3] = rotation
    transform[:3, 3] = translation
    return transform


def invert(transform: np.ndarray) -> np.ndarray:
    rot = transform[:3, :3]
    inverse = np.eye(4)
    inverse[:3, :3] = rot.T
    inverse[:3, 3] = -rot.T @ transform[:3, 3]
    return inverse


def quaternion_to_matrix(q_xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix to a unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method)."""
    m = np.asarray(rot, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_to_transform(translation, quaternion_xyzw) -> np.ndarray:
    return make_transform(quaternion_to_matrix(quaternion_xyzw), np.asarray(translation, dtype=np.float64))


def transform_to_pose(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation xyz, quaternion xyzw) of a 4x4 transform."""
    return transform[:3, 3].copy(), matrix_to_quaternion(transform[:3, :3])


def look_at_rotation(forward: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """Rotation whose columns are an optical frame (x right, y down, z forward) looking along `forward`."""
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up_hint, dtype=np.float64))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def rotation_to_rpy(rot: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) with rot = Rz(yaw) Ry(pitch) Rx(roll): URDF's and REP-103's order."""
    R = np.asarray(rot, dtype=np.float64)
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    if np.hypot(R[0, 0], R[1, 0]) < 1e-9:          # pitch +-90 degrees: roll and yaw share an axis
        return float(np.arctan2(-R[1, 2], R[1, 1])), pitch, 0.0
    return float(np.arctan2(R[2, 1], R[2, 2])), pitch, float(np.arctan2(R[1, 0], R[0, 0]))


def rpy_to_rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    return (rotation_about_axis(np.array([0.0, 0.0, 1.0]), yaw) @ rotation_about_axis(np.array([0.0, 1.0, 0.0]), pitch)
            @ rotation_about_axis(np.array([1.0, 0.0, 0.0]), roll))
