"""The tracker's spool of received frames: written as they come, bounded, read back as a
sequence that `rigsplat run` takes."""
import os
import signal
import subprocess
import sys

import numpy as np

from gs_conversions import rosmsg
from gs_conversions.bag_repair import reindex
from gs_conversions.names import RIG_FRAME_TYPE
from gs_conversions.sources import from_path
from gs_conversions.spool import FrameSpool, is_spool
from gs_core.sources import simulated
from tests.ros_processes import REPO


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


# A tracker's intake in miniature: frames spooled one by one, each reported once written.
_SPOOL_WRITER = """
import sys, time
from gs_conversions import rosmsg
from gs_conversions.spool import FrameSpool
from gs_core.sources import simulated
source = simulated("room", 3.0, "n1", 6, 80, 60, 0)
spool = FrameSpool(sys.argv[1], source.rig, max_bytes=10**9)
for frame in source.frames():
    spool.write(rosmsg.stamp_to_ns(frame.timestamp), rosmsg.serialize(rosmsg.rig_frame(frame, source.rig)))
    print("spooled", frame.index, flush=True)
time.sleep(600)
"""


def test_a_spool_killed_mid_run_keeps_every_frame_it_was_given(tmp_path):
    """Frames of 80x60 are far under an mcap chunk (1 MiB): without a chunk closed per frame,
    all six would die in the killed process's memory."""
    writer = subprocess.Popen([sys.executable, "-c", _SPOOL_WRITER, str(tmp_path / "received")], cwd=REPO,
                              stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": f"{REPO / 'src'}"})
    try:
        spooled = [writer.stdout.readline().split()[-1] for _ in range(6)]
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait(10)
    assert spooled == ["0", "1", "2", "3", "4", "5"]
    assert not is_spool(tmp_path / "received")           # no index: a killed writer left none
    reindex(tmp_path / "received")
    back = from_path(tmp_path / "received")
    assert [f.index for f in back.frames()] == [0, 1, 2, 3, 4, 5]
