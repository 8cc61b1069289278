"""Tracking one rig frame against a map, on the simulator's living room at 320x240."""
import dataclasses

import numpy as np
import pytest
import torch

from gs_core.raster import se3_exp
from gs_core.tracking import RigTracker
from tests.helpers import room_with_mapper


@pytest.fixture(scope="module")
def two_frames():
    source, frames, views, config, gmap, mapper = room_with_mapper(2, 320, 240)
    mapper.densify(gmap, views[0], frames[0].T_world_rig_gt, 0, frames[0].timestamp)
    return source.rig, frames, gmap, views, mapper.observation_splats(views[1]), config


def pose_error(T_true, T_est):
    delta = np.linalg.inv(T_true) @ T_est
    angle = np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1) / 2, -1, 1)))
    return np.linalg.norm(delta[:3, 3]), angle


@pytest.mark.parametrize("perturbation", [[0.02, -0.01, 0.01, 0.02, -0.01, 0.03],
                                          [0.03, 0.02, -0.01, -0.03, 0.02, -0.035]])
def test_tracking_recovers_the_pose_from_a_perturbed_start(two_frames, perturbation):
    rig, frames, gmap, views, splats, config = two_frames
    # A wider basin than per-frame tracking needs (the motor prior starts within millimetres).
    tracking = dataclasses.replace(config.tracking, iterations=[60, 30, 15], scales=[0.25, 0.5, 1.0],
                                   lr_translation=3e-3, lr_rotation=6e-3)
    truth = frames[1].T_world_rig_gt
    start = truth @ se3_exp(torch.tensor(perturbation, dtype=torch.float64)).numpy()
    start_translation, start_angle = pose_error(truth, start)
    assert start_translation > 0.02 and start_angle > 1.5
    result = RigTracker(rig, tracking, "cpu").track(gmap, views[1], start, None, splats)
    translation, angle = pose_error(truth, result.T_world_rig)
    assert translation < 0.002 and angle < 0.1, (translation, angle)


def test_raw_targets_are_biased_by_splat_overlap(two_frames):
    """Why tracking splats its target: from the true pose, raw targets pull it away."""
    rig, frames, gmap, views, splats, config = two_frames
    truth = frames[1].T_world_rig_gt
    raw = dataclasses.replace(config.tracking, target="raw")
    raw_translation, _ = pose_error(truth, RigTracker(rig, raw, "cpu").track(gmap, views[1], truth).T_world_rig)
    splat_translation, _ = pose_error(truth, RigTracker(rig, config.tracking, "cpu").track(
        gmap, views[1], truth, None, splats).T_world_rig)
    assert raw_translation > 0.005
    assert splat_translation < raw_translation / 3
