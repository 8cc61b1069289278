"""Tracking health on a corrupted stream: wrong depth and a frozen camera send it to lost
(the frames take the encoder's pose, not a wrong alignment), and it recovers once the images
are right again; a clean stream never leaves tracking."""
import dataclasses

import numpy as np
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.frames import CameraImage
from gs_core.pipeline import FrameTracker
from gs_core.sources import simulated
from gs_core.tracking_health import DEGRADED, LOST, TRACKING, TrackingHealth
from gs_core.tracking import TrackingResult

WRONG_DEPTH, FROZEN = (6, 7), (10, 11)


def error_cm(T, truth):
    return 100 * float(np.linalg.norm((np.linalg.inv(truth) @ T)[:3, 3]))


@pytest.fixture(scope="module")
def corrupted_run():
    source = simulated("room", 3.0, "n1", 15, 320, 240, 0)
    frames = list(source.frames())
    tracker = FrameTracker(source.rig, SlamConfig(), torch.device("cpu"))
    out = []
    for k, frame in enumerate(frames):
        if k in WRONG_DEPTH:       # a depth unit or scale wrong by 15 %
            frame = dataclasses.replace(frame, images={n: CameraImage(im.rgb, im.depth * 1.15)
                                                       for n, im in frame.images.items()})
        if k in FROZEN:            # the driver repeats frame 9's images while the motor turns
            frame = dataclasses.replace(frame, images=frames[9].images)
        out.append((frame, tracker.track(frame, None, frame.T_world_rig_gt if k == 0 else None)))
    return tracker, out


def test_wrong_depth_and_a_frozen_camera_are_lost_and_take_the_encoder_pose(corrupted_run):
    _, run = corrupted_run
    for k in WRONG_DEPTH + FROZEN:
        frame, tracked = run[k]
        assert tracked.health.frame_state == LOST, (k, tracked.health)
        assert tracked.from_encoder
        assert error_cm(tracked.T_world_rig, frame.T_world_rig_gt) < 1.0, k
    assert any("frozen" in reason for reason in run[FROZEN[0]][1].health.reasons)


def test_health_recovers_after_the_corruption_and_the_poses_stay_right(corrupted_run):
    tracker, run = corrupted_run
    states = [tracked.health.state for _, tracked in run[1:]]
    assert states[-1] == TRACKING, states
    assert states[:WRONG_DEPTH[0] - 1] == [TRACKING] * (WRONG_DEPTH[0] - 1), states
    # good frames after a loss: their own verdict is tracking, and their alignment is used
    for k in range(FROZEN[-1] + 1, len(run)):
        frame, tracked = run[k]
        assert tracked.health.frame_state == TRACKING and not tracked.from_encoder, (k, tracked.health)
        assert error_cm(tracked.T_world_rig, frame.T_world_rig_gt) < 0.1, k
    assert tracker.health.frames[LOST] == len(WRONG_DEPTH + FROZEN)


def test_a_state_change_is_reported_once_and_recovery_waits_for_good_frames():
    config = SlamConfig().tracking
    health = TrackingHealth(config)
    good = TrackingResult(np.eye(4), pixels=10000, residual_variance=1.0)
    for _ in range(5):
        assert not health.assess(good, np.zeros(6), []).changed
    fewer = TrackingResult(np.eye(4), pixels=3000, residual_variance=1.0)
    verdict = health.assess(fewer, np.zeros(6), [])
    assert verdict.state == DEGRADED and verdict.changed
    lost = health.assess(TrackingResult(np.eye(4), pixels=10000, residual_variance=100.0), np.zeros(6), [])
    assert lost.state == LOST and lost.changed and "residual" in lost.reasons[0]
    first_good = health.assess(good, np.zeros(6), [])
    assert first_good.state == LOST and not first_good.changed
    assert health.assess(good, np.zeros(6), []).changed
    assert health.state == TRACKING
    far = health.assess(good, np.array([0.2, 0, 0, 0, 0, 0]), [])
    assert far.frame_state == LOST and "from the encoder" in far.reasons[0]


def test_a_first_frame_without_encoder_reading_is_not_taken_for_disagreement():
    """Frame 0 without a reading (the encoder's first message came after it), then a jump of
    two frames: the prediction is no encoder turn, so 6 degrees from it is no disagreement
    (measured: taken for one, the frame went to the wrong pose and tracking followed it)."""
    source = simulated("room", 3.0, "n1", 3, 320, 240, 0)
    frames = list(source.frames())
    tracker = FrameTracker(source.rig, SlamConfig(), torch.device("cpu"))
    first = dataclasses.replace(frames[0], motor_angle=float("nan"))
    tracker.track(first, None, first.T_world_rig_gt)
    tracked = tracker.track(frames[2], None)
    assert tracked.health.frame_state != LOST and not tracked.from_encoder, tracked.health
    assert error_cm(tracked.T_world_rig, frames[2].T_world_rig_gt) < 0.1
