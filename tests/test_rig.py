import dataclasses

import numpy as np
import pytest

from gs_core.geometry import invert, matrix_to_quaternion, quaternion_to_matrix, rotation_about_line
from gs_core.rig import CalibrationError, Rig, default_rig


def test_yaml_round_trip_keeps_every_field():
    rig = default_rig(320, 240)
    back = Rig.from_yaml(rig.to_yaml())
    assert back.camera_names == ("up", "mid", "down")
    for a, b in zip(rig.cameras, back.cameras):
        assert (a.width, a.height, a.depth_scale) == (b.width, b.height, b.depth_scale)
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.T_base_cam, b.T_base_cam, atol=1e-12)
    np.testing.assert_allclose(back.axis_direction, rig.axis_direction)
    assert back.rate_rad_per_s == pytest.approx(rig.rate_rad_per_s)


def test_a_cameras_clock_offset_survives_the_yaml():
    rig = default_rig()
    up = dataclasses.replace(rig.camera("up"), time_offset_s=0.0121)
    rig = dataclasses.replace(rig, cameras=(up, *rig.cameras[1:]))
    back = Rig.from_yaml(rig.to_yaml())
    assert [c.time_offset_s for c in back.cameras] == [0.0121, 0.0, 0.0]


def test_camera_pose_is_base_times_motor_times_extrinsic():
    rig = default_rig()
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = [1.0, 2.0, 1.2]
    angle = 0.7
    rig_pose = rig.rig_pose(T_world_base, angle)
    cam = rig.camera("up")
    expected = T_world_base @ rotation_about_line(rig.axis_point, rig.axis_direction, angle) @ cam.T_base_cam
    np.testing.assert_allclose(rig.camera_pose(rig_pose, "up"), expected)
    # A turn about the vertical axis keeps the camera's height and its distance to the axis.
    c0 = rig.camera_pose(rig.rig_pose(T_world_base, 0.0), "up")[:3, 3]
    c1 = rig.camera_pose(rig_pose, "up")[:3, 3]
    assert c0[2] == pytest.approx(c1[2])
    assert np.linalg.norm(c0[:2] - [1, 2]) == pytest.approx(np.linalg.norm(c1[:2] - [1, 2]))
    assert np.linalg.norm(c0 - c1) > 0.01


def test_default_rig_cameras_look_forward_and_pitch_apart():
    rig = default_rig()
    forward = {c.name: c.T_base_cam[:3, 2] for c in rig.cameras}
    assert forward["mid"] == pytest.approx([1, 0, 0])
    assert forward["up"][2] > 0.3 and forward["down"][2] < -0.3
    for cam in rig.cameras:
        R = cam.T_base_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert cam.T_base_cam[:3, 1] @ [0, 0, 1] < 0        # image y points down


def test_quaternion_round_trip_and_inverse():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(q)
        q2 = matrix_to_quaternion(R)
        np.testing.assert_allclose(quaternion_to_matrix(q2), R, atol=1e-12)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        np.testing.assert_allclose(invert(T) @ T, np.eye(4), atol=1e-12)


def _yaml_with(path, mutate):
    data = default_rig().to_dict()
    mutate(data)
    import yaml
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["rig"]["cameras"][1].pop("K"), "rig.cameras[mid].K"),
    (lambda d: d["rig"]["cameras"][0].update(width=-3), "rig.cameras[up].width"),
    (lambda d: d["rig"]["motor"].update(axis_direction=[0, 0, 0]), "rig.motor.axis_direction"),
    (lambda d: d["rig"]["motor"].update(axis_point=[0, 0]), "rig.motor.axis_point"),
    (lambda d: d["rig"]["cameras"][2]["T_base_cam"].update(quaternion_xyzw=[0, 0, "x", 1]),
     "rig.cameras[down].T_base_cam.quaternion_xyzw"),
    (lambda d: d["rig"]["cameras"][2].update(T_base_cam=[1.0] * 16), "rig.cameras[down].T_base_cam"),
    (lambda d: d["rig"].pop("cameras"), "rig.cameras"),
    (lambda d: d["rig"]["cameras"][1].update(name="up"), "rig.cameras"),
    (lambda d: d["rig"]["cameras"][1]["K"].__setitem__(slice(6, 8), [5.0, 5.0]), "rig.cameras[mid].K"),  # not pinhole
    (lambda d: d["rig"]["motor"].update(axis_point=[1e300, 0, 0]), "rig.motor.axis_point"),
    (lambda d: d["rig"]["motor"].update(rate_deg_per_s=-45.0), "rig.motor.rate_deg_per_s"),
    (lambda d: d["rig"]["cameras"][0].update(time_offset_s=0.6), "rig.cameras[up].time_offset_s"),
])
def test_malformed_calibration_names_file_and_field(tmp_path, mutate, field):
    path = _yaml_with(tmp_path / "rig.yaml", mutate)
    with pytest.raises(CalibrationError) as info:
        Rig.load(path)
    assert str(path) in str(info.value)
    assert f"'{field}" in str(info.value)


def test_unreadable_or_invalid_yaml(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        Rig.load(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("rig: [unclosed")
    with pytest.raises(CalibrationError, match="not valid YAML"):
        Rig.load(bad)


def test_scaled_camera_keeps_pixel_centres():
    cam = default_rig(640, 480).camera("mid")
    half = cam.scaled(320, 240)
    assert half.fx == pytest.approx(cam.fx / 2)
    # Pixel centre (0,0) at 320x240 covers pixels (0..1, 0..1) at 640x480: centre 0.5.
    assert (0.0 - half.cx) / half.fx == pytest.approx((0.5 - cam.cx) / cam.fx)
