"""The lens falloff: estimated from a turn, kept in rig.yaml, divided out of the views."""
import dataclasses

import numpy as np
import pytest
import torch

from gs_core.config import ExposureConfig
from gs_core.frames import CameraImage
from gs_core.rig import Rig, default_rig
from gs_core.sim import RigSimulator, SimConfig
from gs_core.sim.effects import REALISTIC, CameraEffects
from gs_core.sources import FrameSource
from gs_core.views import view_of
from gs_core.vignetting import calibrated_source, estimate, falloff, radius_squared


def _turn(effects, frames=12):
    with RigSimulator(SimConfig(noise="n1", deg_per_frame=3.0, frames=frames, width=160, height=120,
                                effects=effects)) as sim:
        return sim.rig, [sim.frame(k) for k in range(frames)]


@pytest.mark.parametrize("strength", [0.25, 0.4])
def test_the_falloff_is_estimated_from_a_turn_through_exposure_noise_and_jpeg(strength):
    rig, frames = _turn(dataclasses.replace(REALISTIC, vignetting=strength, depth_shift_px=0.0))
    r2 = np.array([0.25, 0.5, 1.0])
    truth = 1 - strength * r2 * (2 - r2)          # the simulator's lens (sim/effects.py)
    for camera in rig.camera_names:
        a, b = estimate(rig, frames, camera)
        # exp(a r^2 + b r^4) is not the simulator's curve: at 40 % the best fit of it is 3 % off
        np.testing.assert_allclose(np.exp(a * r2 + b * r2 ** 2), truth, atol=0.04)


def test_a_lens_without_falloff_is_estimated_flat():
    rig, frames = _turn(CameraEffects(exposure=0.1, full_well=4000.0))
    for camera in rig.camera_names:
        a, b = estimate(rig, frames, camera)
        assert abs(1 - np.exp(a + b)) < 0.02


def test_vignetting_is_kept_in_rig_yaml_and_views_divide_it_out():
    rig = default_rig(40, 30)
    lens = dataclasses.replace(rig.cameras[1], vignetting=(-0.5, 0.2))
    rig = dataclasses.replace(rig, cameras=(rig.cameras[0], lens, rig.cameras[2]))
    again = Rig.from_yaml(rig.to_yaml())
    assert again.camera("mid").vignetting == (-0.5, 0.2) and again.camera("up").vignetting == (0.0, 0.0)
    assert "vignetting" not in rig.to_dict()["rig"]["cameras"][0]
    assert again.camera("mid").scaled(80, 60).vignetting == (-0.5, 0.2)
    scene = np.full((30, 40, 3), 0.5)
    recorded = np.rint(255 * scene * falloff(lens)[..., None]).astype(np.uint8)
    view = view_of(lens, CameraImage(recorded, np.ones((30, 40), np.float32)), torch.device("cpu"))
    assert float((view.color - 0.5).abs().max()) < 0.01
    assert falloff(lens)[15, 20] > 0.999 and falloff(lens)[0, 0] == pytest.approx(np.exp(-0.3), rel=1e-6)
    assert radius_squared(30, 40)[0, 0] == pytest.approx(1.0)


def test_a_run_estimates_the_falloff_once_and_still_gets_every_frame():
    rig, frames = _turn(dataclasses.replace(REALISTIC, vignetting=0.3, depth_shift_px=0.0), frames=20)
    calls = []

    def source_frames():
        calls.append(1)
        return iter(frames)
    source = FrameSource(rig, source_frames, len(frames), "sim")
    calibrated = calibrated_source(source, ExposureConfig())
    assert all(1 - np.exp(sum(cam.vignetting)) > 0.2 for cam in calibrated.rig.cameras)
    assert [f.index for f in calibrated.frames()] == list(range(20))
    assert [f.index for f in calibrated.frames()] == list(range(20))        # a second pass starts over
    assert len(calls) == 2
    # a calibration that has it, or "calibration", is left as it is
    assert calibrated_source(calibrated, ExposureConfig()) is calibrated
    assert calibrated_source(source, ExposureConfig(vignetting="calibration")) is source
