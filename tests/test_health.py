"""Health without DDS: the levels and rates of gs_node.health, and the
Odometry covariance from the geometric tracker's normal matrix."""
import numpy as np
import pytest
import torch

from gs_core.tracking import TrackingResult, pose_covariance, skew
from gs_node.health import ERROR, OK, WARN, HealthMonitor


def monitor(timeout=2.0, window=5.0):
    health = HealthMonitor(started=100.0, input_timeout_s=timeout, window_s=window)
    health.expect("rig/frame")
    return health


def test_ok_until_an_expected_input_is_silent_for_the_timeout_then_warn():
    health = monitor()
    assert health.status(101.0).level == OK
    late = health.status(102.5)
    assert late.level == WARN and "no input on rig/frame for 2 s" in late.message, late
    assert late.values["level"] == "WARN"
    health.arrived("rig/frame", 103.0)
    assert health.status(103.5).level == OK                 # it came: OK again
    assert health.status(105.2).level == WARN               # and silent again


def test_a_timeout_of_zero_never_warns_of_silence():
    assert monitor(timeout=0.0).status(1000.0).level == OK


def test_drops_in_the_window_warn_and_age_out():
    health = monitor(timeout=0.0)
    health.dropped(101.0)
    status = health.status(101.5, {"dropped_bad_size": 1})
    assert status.level == WARN and "1 inputs dropped" in status.message
    assert status.values["dropped_bad_size"] == "1"          # the counts stay in the key/values
    assert health.status(106.5).level == OK


def test_a_failed_callback_is_an_error_over_a_warning():
    health = monitor()
    health.failed(102.0)
    status = health.status(103.0)
    assert status.level == ERROR and status.message.startswith("1 callbacks failed"), status
    assert "no input on rig/frame" in status.message         # what else is wrong is still said
    assert health.status(107.5).level == WARN                # out of the window: the silence is left


def test_a_problem_the_node_reports_warns():
    status = monitor(timeout=0.0).status(101.0, problems=["no calibration on rig/calibration for 6 s"])
    assert status.level == WARN and status.message == "no calibration on rig/calibration for 6 s"


def test_input_rates_over_the_window():
    health = monitor(window=5.0)
    for k in range(20):                                     # 10 Hz from t=100 ...
        health.arrived("rig/frame", 100.0 + 0.1 * k)
    assert health.rate_hz("rig/frame", 102.0) == pytest.approx(10.0, abs=0.6)   # younger than the window
    for k in range(20, 60):                                 # ... to t=105.9
        health.arrived("rig/frame", 100.0 + 0.1 * k)
    assert health.rate_hz("rig/frame", 106.0) == pytest.approx(10.0, abs=0.3)
    assert health.status(106.0).values["rate_hz rig/frame"] == "10.00"
    assert health.rate_hz("rig/frame", 109.0) == pytest.approx(20 / 5.0, abs=0.3)     # 104 .. 105.9
    assert health.rate_hz("never", 106.0) == 0.0


def _rotation(axis, angle):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = skew(axis)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_pose_covariance_is_inverse_information_times_variance_in_the_parent_axes():
    information = np.diag([1e6, 4e6, 1e6, 1e4, 1e4, 4e4])
    result = TrackingResult(np.eye(4), information=information, residual_variance=2.0)
    body = np.linalg.inv(information) * 2.0
    assert np.allclose(pose_covariance(result, np.eye(3)), body)
    R = _rotation([0, 0, 1], np.pi / 2)                      # rig x along parent y
    turned = pose_covariance(result, R)
    assert turned[1, 1] == pytest.approx(body[0, 0]) and turned[0, 0] == pytest.approx(body[1, 1])
    assert turned[5, 5] == pytest.approx(body[5, 5])
    # a child 1 m along the rig's x: the rig's yaw uncertainty moves it along y
    lever = pose_covariance(result, np.eye(3), np.array([1.0, 0.0, 0.0]))
    assert lever[1, 1] == pytest.approx(body[1, 1] + body[5, 5])
    assert lever[1, 5] == pytest.approx(body[5, 5])
    assert np.all(np.linalg.eigvalsh(lever) >= -1e-15)


def test_no_covariance_without_a_normal_matrix():
    assert pose_covariance(None, np.eye(3)) is None
    assert pose_covariance(TrackingResult(np.eye(4)), np.eye(3)) is None       # the render method


def test_the_geometric_tracker_gives_a_small_positive_covariance():
    from gs_core.config import SlamConfig
    from gs_core.pipeline import FrameTracker
    from gs_core.sources import simulated
    source = simulated("room", 3.0, "n1", 2, 160, 120, 0)
    tracker = FrameTracker(source.rig, SlamConfig(), torch.device("cpu"))
    frames = list(source.frames())
    tracker.track(frames[0], None, frames[0].T_world_rig_gt)
    tracked = tracker.track(frames[1], None)
    covariance = pose_covariance(tracked.tracking, tracked.T_world_rig[:3, :3])
    assert covariance is not None and covariance.shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(covariance) > 0)
    sigma_translation, sigma_rotation = np.sqrt(np.diag(covariance)[:3]), np.sqrt(np.diag(covariance)[3:])
    assert np.all(sigma_translation < 0.01), sigma_translation              # well under a centimetre
    assert np.all(sigma_rotation < np.radians(1.0)), sigma_rotation
