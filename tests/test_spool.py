"""The tracker's spool of received frames: written as they come, bounded, read back as a
sequence that `rigsplat run` takes."""
import numpy as np

from gs_conversions import rosmsg
from gs_conversions.names import RIG_FRAME_TYPE
from gs_conversions.sources import from_path
from gs_conversions.spool import FrameSpool, is_spool
from gs_core.sources import simulated


def test_spooled_frames_read_back_in_order_each_once_and_the_bound_holds(tmp_path):
    source = simulated("room", 3.0, "n1", 4, 80, 60, 0)
    frames = list(source.frames())
    messages = [rosmsg.serialize(rosmsg.rig_frame(f, source.rig)) for f in frames]
    assert rosmsg.deserialize(messages[0], RIG_FRAME_TYPE).frame_index == 0
    spool = FrameSpool(tmp_path / "received", source.rig, max_bytes=3 * len(messages[0]) + 10)
    for frame, cdr in zip(frames[:3], messages[:3]):
        assert spool.write(rosmsg.stamp_to_ns(frame.timestamp), cdr)
    assert not spool.write(rosmsg.stamp_to_ns(frames[3].timestamp), messages[3])     # past the bound
    spool.close()
    assert spool.frames_written == 3 and spool.frames_refused == 1
    assert is_spool(tmp_path / "received")
    back = from_path(tmp_path / "received")
    read = list(back.frames())
    assert [f.index for f in read] == [0, 1, 2] and back.length == 3
    assert np.array_equal(read[1].images["mid"].rgb, frames[1].images["mid"].rgb)
    assert np.allclose(read[1].images["mid"].depth, frames[1].images["mid"].depth, atol=1e-3)
    assert read[2].motor_angle == frames[2].motor_angle
    assert back.rig.to_yaml() == source.rig.to_yaml()
