"""The static transform tree (/tf_static: child -> (parent, T_parent_child)): looking a
transform up, and joining camera drivers' own trees under the rig.

Camera drivers (realsense2_camera) publish their images in an optical frame below a tree of
their own (`up_link -> up_color_frame -> up_color_optical_frame`) that nothing connects to
the robot. With a calibration, the rig knows where each camera is; one transform from the
head frame to the root of each driver's tree puts its optical frame there, and TF has one
root instead of one per driver."""
from __future__ import annotations

import numpy as np

StaticTree = dict[str, tuple[str, np.ndarray]]


def lookup_static(tree: StaticTree, parent: str, child: str) -> np.ndarray | None:
    """T_parent_child through the static tree, or None when `child` does not hang below `parent`."""
    T = np.eye(4)
    frame, seen = child, set()
    while frame != parent:
        if frame not in tree or frame in seen:
            return None
        seen.add(frame)
        up, T_up_frame = tree[frame]
        T = T_up_frame @ T
        frame = up
    return T


def tree_root(tree: StaticTree, frame: str) -> tuple[str, np.ndarray]:
    """(the topmost frame above `frame`, T_root_frame); `frame` itself when nothing is above it."""
    T = np.eye(4)
    seen = set()
    while frame in tree and frame not in seen:
        seen.add(frame)
        up, T_up_frame = tree[frame]
        T = T_up_frame @ T
        frame = up
    return frame, T


def driver_links(tree: StaticTree, image_frames: dict[str, str], T_head_cam: dict[str, np.ndarray],
                 own_frames: set[str]) -> dict[str, np.ndarray]:
    """root frame -> T_head_root for each camera (in `image_frames`' order) whose images'
    frame hangs in a tree of the driver's own: its root is not one of `own_frames` (the
    rig's: head, cameras, mount, odom, map). A root two cameras share is joined by the first."""
    links: dict[str, np.ndarray] = {}
    for name, frame in image_frames.items():
        if not frame or frame in own_frames:
            continue
        root, T_root_image = tree_root(tree, frame)
        if root in own_frames or root in links:
            continue
        links[root] = np.asarray(T_head_cam[name], dtype=np.float64) @ np.linalg.inv(T_root_image)
    return links
