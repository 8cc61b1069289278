"""The rig as a URDF, from its calibration: for robot_state_publisher (which turns rig_driver's
/joint_states into TF) and RViz's RobotModel display.

Links: the mount (base_frame), the rotating head (rig_base) and one optical frame per camera
(cam_<name>), with the names rig_driver's TF uses, so the two agree. The motor is a
continuous joint about the calibrated axis. The axis need not pass through the head's origin
(axis_point): URDF turns a child about its joint's own origin, so an offset axis gets a link
of its own on the axis, `<head>_axis`, and a fixed joint from it back to the head. With such
an axis, run robot_state_publisher or rig_driver's mount -> head transform, not both: TF
allows one parent per frame.
"""
from __future__ import annotations

import numpy as np

from gs_core.geometry import rotation_to_rpy
from gs_core.rig import Rig

from .names import HEAD_FRAME, MOTOR_JOINT, MOUNT_FRAME, camera_frame

CAMERA_BOX_M = (0.025, 0.09, 0.025)       # a D435's size, in the optical frame (z forward)


def _origin(T: np.ndarray) -> str:
    roll, pitch, yaw = rotation_to_rpy(T[:3, :3])
    x, y, z = T[:3, 3]
    return f'<origin xyz="{x:.9g} {y:.9g} {z:.9g}" rpy="{roll:.9g} {pitch:.9g} {yaw:.9g}"/>'


def rig_urdf(rig: Rig, frame_prefix: str = "", mount_frame: str = MOUNT_FRAME, head_frame: str = HEAD_FRAME,
             joint: str = MOTOR_JOINT) -> str:
    mount, head = frame_prefix + mount_frame, frame_prefix + head_frame
    axis = np.asarray(rig.axis_direction, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    point = np.asarray(rig.axis_point, dtype=np.float64)
    offset = bool(np.linalg.norm(point) > 1e-12)
    lines = ['<?xml version="1.0"?>', f'<!-- rigsplat: rig "{rig.name}", generated from its calibration -->',
             f'<robot name="{rig.name or "rig"}">', f'  <link name="{mount}"/>', f'  <link name="{head}"/>']
    turning = f"{head}_axis" if offset else head
    if offset:
        lines.append(f'  <link name="{turning}"/>')
    at_axis = np.eye(4)
    at_axis[:3, 3] = point
    lines += [f'  <joint name="{joint}" type="continuous">', f'    <parent link="{mount}"/>',
              f'    <child link="{turning}"/>', f"    {_origin(at_axis)}",
              f'    <axis xyz="{axis[0]:.9g} {axis[1]:.9g} {axis[2]:.9g}"/>', "  </joint>"]
    if offset:
        back = np.eye(4)
        back[:3, 3] = -point
        lines += [f'  <joint name="{turning}_to_{head}" type="fixed">', f'    <parent link="{turning}"/>',
                  f'    <child link="{head}"/>', f"    {_origin(back)}", "  </joint>"]
    size = " ".join(f"{v:g}" for v in CAMERA_BOX_M)
    for cam in rig.cameras:
        link = frame_prefix + camera_frame(cam.name)
        lines += [f'  <link name="{link}">', "    <visual>", f'      <geometry><box size="{size}"/></geometry>',
                  "    </visual>", "  </link>",
                  f'  <joint name="{head}_to_{link}" type="fixed">', f'    <parent link="{head}"/>',
                  f'    <child link="{link}"/>', f"    {_origin(cam.T_base_cam)}", "  </joint>"]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
