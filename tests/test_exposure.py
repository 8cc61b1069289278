"""Each camera image's exposure, fitted against the map (gs_core.exposure)."""
import dataclasses

import numpy as np
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.exposure import ExposureEstimator, fit_affine, fit_gain
from gs_core.slam import RigSlam
from gs_core.sources import simulated
from gs_core.views import frame_views


def test_the_gain_fit_is_unbiased_by_noise_where_a_least_squares_slope_shrinks():
    rng = np.random.default_rng(0)
    radiance = torch.as_tensor(rng.uniform(0.1, 0.9, 20000))
    rendered = radiance + torch.as_tensor(rng.normal(0, 0.05, 20000))      # the map's own error
    observed = 1.1 * radiance + torch.as_tensor(rng.normal(0, 0.02, 20000))
    assert fit_gain(rendered, observed, 100) == pytest.approx(1.1, abs=0.003)
    slope, _ = fit_affine(rendered, observed, 100)
    assert slope < 1.08
    assert fit_gain(rendered[:50], observed[:50], 100) is None


@pytest.fixture(scope="module")
def mapped():
    """Two frames of a clean turn mapped as recorded, and a third the map covers."""
    config = SlamConfig.from_dict({"exposure": {"mode": "none"}, "loop": {"enabled": False}})
    source = simulated("room", 1.5, None, 3, 160, 120, 0)
    frames = list(source.frames())
    slam = RigSlam(source.rig, config)
    for frame in frames[:2]:
        slam.process(frame, frame.T_world_rig_gt if frame.index == 0 else None)
    yield source.rig, slam, frames, config


def _brightened(frame, gains):
    images = {name: dataclasses.replace(image, rgb=np.clip(np.rint(image.rgb * gains[name]), 0, 255).astype(np.uint8))
              for name, image in frame.images.items()}
    return dataclasses.replace(frame, images=images)


def test_the_exposure_estimate_recovers_an_injected_gain_and_views_undo_it(mapped):
    rig, slam, frames, config = mapped
    estimator = ExposureEstimator(rig, dataclasses.replace(config.exposure, mode="gain"), "auto",
                                  torch.device("cpu"), config.densify.max_depth)
    gains = {"up": 1.12, "mid": 0.9, "down": 1.0}
    frame = _brightened(frames[2], gains)
    reference = (frames[0], slam.poses[0])      # a keyframe, as MapBuilder gives
    estimated = estimator.estimate(frame, slam.map, frames[2].T_world_rig_gt, reference)
    for name, gain in gains.items():
        assert estimated.images[name].exposure[0] == pytest.approx(gain, abs=0.01), name
        assert estimated.images[name].exposure[1] == 0.0
    # the views are in the map's brightness: as the image before the gain, to the gain fit's error
    corrected = frame_views(rig, estimated, torch.device("cpu"), config.densify.max_depth)["mid"].color
    original = frame_views(rig, frames[2], torch.device("cpu"), config.densify.max_depth)["mid"].color
    assert (corrected - original).abs().mean() < 0.006
    assert estimator.fitted == 3 and estimator.kept == 0
    # off: the frame as it came
    off = ExposureEstimator(rig, config.exposure, "auto", torch.device("cpu"), config.densify.max_depth)
    assert off.estimate(frame, slam.map, frames[2].T_world_rig_gt) is frame


def test_an_image_the_map_does_not_cover_keeps_its_brightness(mapped):
    rig, slam, frames, config = mapped
    estimator = ExposureEstimator(rig, dataclasses.replace(config.exposure, mode="gain"), "auto",
                                  torch.device("cpu"), config.densify.max_depth)
    turned = frames[2].T_world_rig_gt @ rig.motor_transform(np.pi)      # looking the other way
    estimated = estimator.estimate(frames[2], slam.map, turned)
    assert all(image.exposure is None for image in estimated.images.values())
    assert estimator.kept == 3
