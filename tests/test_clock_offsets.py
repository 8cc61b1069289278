"""Each camera's clock against the middle camera's, estimated while tracking from where their
depth overlaps (gs_core.clock_offsets)."""
import pytest
import torch

from gs_core.config import SlamConfig
from gs_core.gaussian_map import GaussianMap
from gs_core.pipeline import FrameTracker
from gs_core.sim.effects import CameraEffects
from gs_core.sources import simulated

# up exposes 12 ms after the middle camera, down 15 ms before it; 45 degrees a second.
OFFSETS_MS = {"up": 12.0, "down": -15.0}


def _estimates(stamped_at_exposure: bool) -> dict:
    offsets = (OFFSETS_MS["up"], 0.0, OFFSETS_MS["down"])
    # Exposed apart and stamped so (free-running cameras), or exposed at the trigger and
    # stamped that far before it (a driver's latency).
    effects = CameraEffects(color_offsets_ms=offsets) if stamped_at_exposure else \
        CameraEffects(clock_offsets_ms=offsets)
    source = simulated("room", 1.5, "n1", 12, 160, 120, 0, fps=30.0, effects=effects)
    tracker = FrameTracker(source.rig, SlamConfig(), torch.device("cpu"))
    for frame in source.frames():
        tracker.validate(frame)
        tracker.track(frame, GaussianMap(), frame.T_world_rig_gt if frame.index == 0 else None)
    return tracker.clock_offsets.estimates()


def test_cameras_whose_stamps_are_off_their_exposure_are_found_off_by_that_much():
    found = _estimates(stamped_at_exposure=False)
    assert set(found) == set(OFFSETS_MS)
    for name, offset_ms in OFFSETS_MS.items():
        assert found[name].offset_s * 1000 == pytest.approx(offset_ms, abs=1.0), found[name]
        assert found[name].frames >= 10
    # 12 ms at 45 degrees a second is 0.54 degrees of turn
    assert found["up"].yaw_deg == pytest.approx(0.54, abs=0.05)


def test_cameras_stamped_at_their_exposure_show_no_offset():
    found = _estimates(stamped_at_exposure=True)
    assert set(found) == set(OFFSETS_MS)
    assert all(abs(f.offset_s) < 0.001 for f in found.values()), found
