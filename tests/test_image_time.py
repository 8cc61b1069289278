"""Each image at the rig pose of its own stamp: free-running cameras, RGB off the depth
trigger, frames assembled from them, and the clear error when they do not assemble."""
import dataclasses
import math
import re

import numpy as np
import pytest

from gs_conversions.bagio import BagError, RigBag, write_bag
from gs_core.frames import ImageTime
from gs_core.image_time import depth_in_color_view, image_camera, motor_turn
from gs_core.sim import RigSimulator, SimConfig
from gs_core.sim.effects import CameraEffects
from gs_core.sync import FrameAssembler
from tests.helpers import small_rig, synthetic_frames

MS = 1_000_000


@pytest.fixture(scope="module")
def late_frame():
    """A frame of a rig turning 45 degrees/s whose up camera exposes 10 ms late and whose
    mid depth exposes 8 ms before its colour."""
    effects = CameraEffects(color_offsets_ms=(10.0, 0.0, 0.0), depth_offsets_ms=(0.0, -8.0, 0.0))
    with RigSimulator(SimConfig(deg_per_frame=1.5, fps=30.0, frames=3, width=160, height=120,
                                effects=effects)) as sim:
        frame = sim.frame(1)
        renders = {}
        for name in ("up", "mid"):
            at_own = image_camera(sim.rig, frame, name)
            renders[name] = (sim.render(at_own, frame.T_world_rig_gt @ at_own.T_base_cam),
                             sim.render(sim.rig.camera(name), frame.T_world_rig_gt @ sim.rig.camera(name).T_base_cam))
        yield sim.rig, frame, renders


def test_an_image_stamped_10_ms_late_is_rendered_at_the_pose_of_its_own_stamp(late_frame):
    rig, frame, renders = late_frame
    up = frame.images["up"]
    assert math.isclose(up.color_time.stamp - frame.timestamp, 0.010, abs_tol=1e-6)
    # 10 ms at 45 degrees/s: the encoder says 0.45 degrees further
    assert math.isclose(math.degrees(motor_turn(rig, frame, up.color_time)), 0.45, rel_tol=1e-3)
    at_own, at_frame_stamp = renders["up"]
    np.testing.assert_array_equal(at_own.rgb, up.rgb)
    assert np.abs(at_frame_stamp.rgb.astype(int) - up.rgb).mean() > 2.0
    # the reference camera's image is the frame's own
    assert frame.images["mid"].color_time is None
    assert image_camera(rig, frame, "mid") is rig.camera("mid")


def test_depth_exposed_before_its_colour_is_moved_to_the_colour_pose(late_frame):
    rig, frame, renders = late_frame
    at_colour = renders["mid"][0].depth
    raw = frame.images["mid"].depth
    moved = depth_in_color_view(rig, frame).images["mid"]
    assert moved.depth_time == moved.color_time
    both = (moved.depth > 0) & (at_colour > 0)
    assert both.mean() > 0.95
    error = np.abs(moved.depth - at_colour)[both]
    raw_error = np.abs(raw - at_colour)[(raw > 0) & (at_colour > 0)]
    assert np.median(error) < 0.1 * np.median(raw_error), (np.median(error), np.median(raw_error))
    # a triggered, registered frame keeps its depth; a frame already moved is not moved again
    up_only = depth_in_color_view(rig, dataclasses.replace(frame, images={"up": frame.images["up"]}))
    assert up_only.images["up"].depth is frame.images["up"].depth
    assert depth_in_color_view(rig, up_only) is up_only


def test_depth_registered_a_pixel_off_its_colour_is_moved_back_by_the_calibration():
    shifted = CameraEffects(depth_shift_px=1.0)
    with RigSimulator(SimConfig(frames=2, width=160, height=120, effects=shifted)) as sim:
        frame = sim.frame(1)
        camera = sim.rig.camera("mid")
        truth = sim.render(camera, frame.T_world_rig_gt @ camera.T_base_cam).depth
    registered = dataclasses.replace(camera, depth_registration_px=(1.0, 0.0))
    rig = dataclasses.replace(sim.rig, cameras=tuple(registered if c.name == "mid" else c for c in sim.rig.cameras))
    raw = frame.images["mid"].depth
    moved = depth_in_color_view(rig, frame).images["mid"].depth
    inner = np.zeros_like(truth, dtype=bool)
    inner[:, 2:-2] = True                          # the column the shift leaves empty is gone for good
    both = inner & (moved > 0) & (truth > 0) & (raw > 0)
    assert both.mean() > 0.85
    error, raw_error = np.abs(moved - truth)[both], np.abs(raw - truth)[both]
    assert np.median(error) < 0.05 * np.median(raw_error), (np.median(error), np.median(raw_error))
    # the other way round makes it worse: the sign is the calibration's
    wrong = dataclasses.replace(rig, cameras=tuple(dataclasses.replace(c, depth_registration_px=(-1.0, 0.0))
                                                   for c in rig.cameras))
    worse = depth_in_color_view(wrong, frame).images["mid"].depth
    assert np.median(np.abs(worse - truth)[both & (worse > 0)]) > np.median(raw_error)


def _feed(assembler, offsets_ms, triggers, period_ms=1000 / 30):
    frames = []
    events = []
    for k in range(triggers):
        for (camera, kind), offset in offsets_ms.items():
            events.append((k * period_ms + offset, camera, kind))
    for stamp_ms, camera, kind in sorted(events):
        pixels = np.zeros((2, 3, 3), np.uint8) if kind == "color" else np.ones((2, 3), np.float32)
        frames += assembler.add_image(camera, kind, int(round(stamp_ms * MS)), pixels)
    return frames + assembler.finish()


FREE_RUNNING = {("up", "color"): 9.0, ("up", "depth"): 3.0, ("mid", "color"): 0.0, ("mid", "depth"): -6.0,
                ("down", "color"): -14.0, ("down", "depth"): -20.0}


def test_free_running_cameras_assemble_by_default_each_image_with_its_own_time():
    assembler = FrameAssembler(("up", "mid", "down"))
    for name in ("up", "mid", "down"):
        assembler.set_camera_size(name, 2, 3)
    for t in range(0, 450, 10):                           # the encoder at 100 Hz, 0.75 rad/s
        assembler.add_motor(t * MS - 50 * MS, 0.75 * (t - 50) / 1000)
    frames = _feed(assembler, FREE_RUNNING, 12)
    # down's depth, 20 ms early, is nearer the next trigger: the last frame has none
    assert len(frames) == 11 and assembler.diagnosis() is None
    frame = frames[3]
    reference = frame.stamp_ns
    assert math.isclose(frame.images["up"].color_time.stamp * 1e9 - reference, 9 * MS, abs_tol=1e3)
    assert math.isclose(frame.images["down"].depth_time.stamp * 1e9 - reference, (1000 / 30 - 20) * MS, abs_tol=1e3)
    assert frame.images["mid"].color_time is None
    expected = 0.75 * (frame.images["up"].color_time.stamp - 0.0) + 0.0
    assert math.isclose(frame.images["up"].color_time.motor_angle, expected, abs_tol=1e-9)


def test_a_camera_on_another_clock_gets_a_diagnosis_naming_it():
    assembler = FrameAssembler(("up", "mid", "down"), nominal_period_s=1 / 30)
    for name in ("up", "mid", "down"):
        assembler.set_camera_size(name, 2, 3)
    offsets = {**FREE_RUNNING, ("down", "color"): 100_000.0, ("down", "depth"): 100_000.0}
    assert _feed(assembler, offsets, 12) == []
    problem = assembler.diagnosis()
    assert "0 of 12 mid colour images" in problem and "another clock" in problem
    assert re.search(r"down color \+99\d\d\d\.\d ms \(outside\)", problem) and "up color +9.0 ms;" in problem


def test_a_bag_whose_frames_do_not_assemble_ends_with_the_clear_error(tmp_path):
    rig = small_rig()
    frames = synthetic_frames(rig, 6)
    for frame in frames:
        late = ImageTime(frame.timestamp + 5.0, float("nan"))
        frame.images["down"] = dataclasses.replace(frame.images["down"], color_time=late, depth_time=late)
    write_bag(tmp_path / "bag", rig, frames)
    with RigBag(tmp_path / "bag") as bag, pytest.raises(BagError) as error:
        list(bag.frames())
    message = str(error.value)
    assert "no rig frame assembled" in message and "one clock" in message
    assert re.search(r"down color \+4\d\d\d\.\d ms \(outside\)", message), message


def test_triggered_bags_keep_frames_without_image_times(tmp_path):
    rig = small_rig()
    write_bag(tmp_path / "bag", rig, synthetic_frames(rig, 4))
    with RigBag(tmp_path / "bag") as bag:
        frames = list(bag.frames())
    assert len(frames) == 4 and bag.assembly_problem is None
    assert all(image.color_time is None and image.depth_time is None for f in frames for image in f.images.values())


def test_image_times_travel_in_rig_frame_messages_and_depth_arrives_at_colour_time(late_frame):
    from gs_conversions import rosmsg
    from gs_conversions.names import RIG_FRAME_TYPE
    rig, frame, _ = late_frame
    data = rosmsg.serialize(rosmsg.rig_frame(frame, rig))
    received, _ = rosmsg.rig_frame_from_msg(rosmsg.deserialize(data, RIG_FRAME_TYPE), rig)
    up, mid = received.images["up"], received.images["mid"]
    assert up.color_time.stamp == pytest.approx(frame.images["up"].color_time.stamp, abs=1e-6)   # float64 s at 1.7e9
    assert up.color_time.motor_angle == frame.images["up"].color_time.motor_angle
    assert mid.color_time is None and mid.depth_time is None        # moved to the frame's (colour) time
    difference = np.abs(mid.depth - depth_in_color_view(rig, frame).images["mid"].depth)
    assert np.median(difference) < 6e-4 and difference.max() < 5e-3      # 16UC1: millimetres on the wire


def test_an_image_stamped_far_from_its_frame_is_refused(late_frame):
    from gs_conversions import rosmsg
    from gs_conversions.names import RIG_FRAME_TYPE
    rig, frame, _ = late_frame
    far = ImageTime(frame.timestamp + 2.0, float("nan"))
    bad = dataclasses.replace(frame, images={**frame.images, "up": dataclasses.replace(frame.images["up"],
                                                                                       color_time=far)})
    msg = rosmsg.deserialize(rosmsg.serialize(rosmsg.rig_frame(bad, rig)), RIG_FRAME_TYPE)
    with pytest.raises(rosmsg.MessageError) as error:
        rosmsg.rig_frame_from_msg(msg, rig)
    assert error.value.reason == "bad_stamp"


def test_the_depth_registration_is_kept_in_rig_yaml_and_a_far_one_refused():
    from gs_core.rig import CalibrationError, Rig
    rig = small_rig()
    registered = dataclasses.replace(rig, cameras=tuple(dataclasses.replace(c, depth_registration_px=(1.0, -0.5))
                                                        for c in rig.cameras))
    again = Rig.from_yaml(registered.to_yaml())
    assert [c.depth_registration_px for c in again.cameras] == [(1.0, -0.5)] * len(rig.cameras)
    assert "depth_registration_px" not in rig.to_yaml()            # none: the field stays out
    far = registered.to_yaml().replace("depth_registration_px: [1.0,", "depth_registration_px: [9.0,", 1)
    assert far != registered.to_yaml()
    with pytest.raises(CalibrationError, match="depth_registration_px' must be two numbers within"):
        Rig.from_yaml(far)
