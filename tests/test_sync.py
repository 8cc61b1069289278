import math

import numpy as np

from gs_core.sync import FrameAssembler

NAMES = ("up", "mid", "down")
MS = 1_000_000


def assembler(**kwargs):
    a = FrameAssembler(NAMES, **kwargs)
    for name in NAMES:
        a.set_camera_size(name, 4, 6)
    return a


def image(kind="color"):
    return np.zeros((4, 6, 3), np.uint8) if kind == "color" else np.ones((4, 6), np.float32)


def feed(a, stamp_ns, cameras=NAMES, jitter_ns=0):
    out = []
    for i, name in enumerate(cameras):
        for kind in ("color", "depth"):
            out += a.add_image(name, kind, stamp_ns + i * jitter_ns, image(kind))
    return out


def test_equal_stamps_make_one_frame_with_interpolated_motor_angle():
    a = assembler()
    a.add_motor(0, 0.0)
    a.add_motor(100 * MS, 1.0)
    frames = feed(a, 25 * MS)
    assert len(frames) == 1
    assert set(frames[0].images) == set(NAMES)
    assert math.isclose(frames[0].motor_angle, 0.25)
    assert not sum(a.drops.values())


def test_free_running_encoder_is_interpolated_across_a_frame_period_and_extrapolated_past_the_newest():
    # readings at 3 Hz, half a period off the images: none within the 0.1 s tolerance
    a = assembler()
    for k in range(3):
        a.add_motor(int((k + 0.5) * 333 * MS), 0.1 * k)
    assert math.isclose(a.motor_angle_at(333 * MS), 0.05, rel_tol=1e-9)
    # past the newest reading (the next is not in yet): the last two readings' rate goes on
    assert math.isclose(a.motor_angle_at(int(2.5 * 333 * MS) + 100 * MS), 0.2 + 0.1 * 100 / 333, rel_tol=1e-9)
    # further than one reading interval past the newest, or readings too far apart: no angle
    assert math.isnan(a.motor_angle_at(int(2.5 * 333 * MS) + 400 * MS))
    sparse = assembler()
    sparse.add_motor(0, 0.0)
    sparse.add_motor(3000 * MS, 1.0)
    assert math.isnan(sparse.motor_angle_at(1500 * MS))


def test_nearest_within_tolerance_groups_free_running_cameras():
    a = assembler(tolerance_s=0.005)
    assert len(feed(a, 1000 * MS, jitter_ns=2 * MS)) == 1
    # 8 ms apart is two triggers: nothing completes
    a2 = assembler(tolerance_s=0.005)
    assert feed(a2, 1000 * MS, jitter_ns=8 * MS) == []


def test_missing_camera_is_dropped_and_counted_when_a_later_frame_completes():
    a = assembler()
    assert feed(a, 0, cameras=("up", "mid")) == []        # down never arrives
    frames = feed(a, 33 * MS)
    assert len(frames) == 1 and frames[0].stamp_ns == 33 * MS
    assert a.drops["incomplete_frame"] == 1


def test_stale_stamps_wrong_sizes_and_missing_camera_info_are_counted():
    a = assembler()
    feed(a, 100 * MS)
    assert a.add_image("up", "color", 50 * MS, image()) == []
    assert a.drops["stale_stamp"] == 1
    assert a.add_image("mid", "color", 200 * MS, np.zeros((5, 6, 3), np.uint8)) == []
    assert a.drops["size_mismatch"] == 1
    fresh = FrameAssembler(NAMES)
    assert fresh.add_image("up", "color", 0, image()) == []
    assert fresh.drops["no_camera_info"] == 1
    assert a.add_image("side", "color", 300 * MS, image()) == []
    assert a.drops["unknown_camera"] == 1


def test_pending_frames_are_bounded():
    a = assembler(max_pending=3)
    for k in range(10):
        feed(a, k * 33 * MS, cameras=("up", "mid"))
    assert a.drops["incomplete_frame"] == 7
    assert a.drops["missing_down"] == 7
    assert len(a._pending) == 3 and all(len(images) <= 8 for images in a._streams.values())


def test_no_motor_reading_keeps_the_frame_with_nan_angle():
    a = assembler()
    (frame,) = feed(a, 0)
    assert math.isnan(frame.motor_angle)
    assert a.warnings["no_motor_reading"] == 1
    a.add_motor(10 * 1000 * MS, float("nan"))
    assert a.drops["motor_not_finite"] == 1


def test_a_calibrated_clock_offset_moves_a_cameras_stamps_before_they_are_matched():
    """up's images are stamped 12 ms before they were exposed: with its time_offset_s they
    take the encoder's angle of their exposure."""
    a = assembler(time_offsets_s={"up": 0.012})
    a.add_motor(0, 0.0)
    a.add_motor(100 * MS, 1.0)
    for kind in ("color", "depth"):
        a.add_image("up", kind, 38 * MS, image(kind))
    frames = feed(a, 50 * MS, cameras=("mid", "down"))
    assert len(frames) == 1
    up = frames[0].images["up"]
    assert up.color_time is None and up.depth_time is None         # at the frame's own time (50 ms)
    assert math.isclose(frames[0].motor_angle, 0.5)
