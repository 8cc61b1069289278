"""The rig's URDF: it parses, names the frames rig_driver's TF uses, and its kinematics at
any motor angle put every camera where the calibration does, offset or tilted axis included."""
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from gs_conversions.urdf import rig_urdf
from gs_core.geometry import rotation_about_axis, rotation_to_rpy, rpy_to_rotation
from gs_core.rig import Rig, default_rig
from rigsplat.cli import main


def _origin(element) -> np.ndarray:
    origin = element.find("origin")
    T = np.eye(4)
    T[:3, :3] = rpy_to_rotation(*map(float, origin.get("rpy").split()))
    T[:3, 3] = [float(v) for v in origin.get("xyz").split()]
    return T


def _forward_kinematics(urdf: str, angle: float) -> dict[str, np.ndarray]:
    """Each link's pose in the root link, with every continuous joint at `angle`."""
    robot = ET.fromstring(urdf)
    links = {link.get("name") for link in robot.findall("link")}
    joints = {j.find("child").get("link"): j for j in robot.findall("joint")}
    roots = links - set(joints)
    assert len(roots) == 1, roots                       # one tree

    def pose(link: str) -> np.ndarray:
        if link not in joints:
            return np.eye(4)
        joint = joints[link]
        T = pose(joint.find("parent").get("link")) @ _origin(joint)
        if joint.get("type") == "continuous":
            turn = np.eye(4)
            turn[:3, :3] = rotation_about_axis(np.array([float(v) for v in joint.find("axis").get("xyz").split()]),
                                               angle)
            T = T @ turn
        return T
    return {link: pose(link) for link in links}


def _offset_tilted_rig() -> Rig:
    from dataclasses import replace
    return replace(default_rig(64, 48), axis_point=np.array([0.03, -0.02, 0.1]),
                   axis_direction=np.array([0.05, 0.02, 1.0]))


@pytest.mark.parametrize("make_rig", [lambda: default_rig(64, 48), _offset_tilted_rig])
def test_the_urdf_puts_every_camera_where_the_calibration_does_at_any_motor_angle(make_rig):
    rig = make_rig()
    urdf = rig_urdf(rig, frame_prefix="robot1/")
    for angle in (0.0, 0.7, -2.5):
        poses = _forward_kinematics(urdf, angle)
        assert set(poses) >= {"robot1/rig_mount", "robot1/rig_base", "robot1/cam_up", "robot1/cam_mid"}
        for cam in rig.cameras:
            expected = rig.motor_transform(angle) @ cam.T_base_cam          # in the mount frame
            np.testing.assert_allclose(poses[f"robot1/cam_{cam.name}"], expected, atol=1e-7)
    joint = ET.fromstring(urdf).find("joint")
    assert joint.get("name") == "rig_motor" and joint.get("type") == "continuous"


def test_rpy_round_trips_including_a_quarter_turn_of_pitch():
    rng = np.random.default_rng(1)
    for roll, pitch, yaw in [*rng.uniform(-3, 3, (20, 3)), (0.3, np.pi / 2, 0.0), (0.0, -np.pi / 2, 1.0)]:
        R = rpy_to_rotation(roll, pitch, yaw)
        np.testing.assert_allclose(rpy_to_rotation(*rotation_to_rpy(R)), R, atol=1e-9)


def test_the_urdf_command_writes_a_file_from_a_calibration(tmp_path, capsys):
    calibration = tmp_path / "rig.yaml"
    default_rig(64, 48).save(calibration)
    assert main(["urdf", str(calibration), "--out", str(tmp_path / "rig.urdf")]) == 0
    assert ET.parse(tmp_path / "rig.urdf").getroot().tag == "robot"
    assert main(["urdf", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err
