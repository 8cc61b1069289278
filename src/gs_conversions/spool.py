"""Every rig frame a tracker received, kept in a bag as it came: what a real-time run could not
track at once stays on disk, and the run can be done again offline from it
(`rigsplat run <out>/received`).

The bag (rosbag2, mcap, uncompressed: the tracker writes it on its intake path) holds the rig's
calibration once on `calibration` (std_msgs/String, rig.yaml text) and each frame on `frame`
(gs_interfaces/RigFrame, the CDR as received). `max_bytes` bounds it: a frame that would pass
the bound is not written, and counted. Each frame is in the file once `write` returns; a
spool killed mid-run lacks only its index, which `rigsplat bag reindex` writes.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

from rosbags.rosbag2 import Reader

from gs_core.frames import RigFrameData
from gs_core.rig import Rig
from gs_core.sources import FrameSource

from . import rosmsg
from .bagio import hand_to_os, new_writer
from .names import RIG_FRAME_TYPE, STRING_TYPE

FRAME_TOPIC, CALIBRATION_TOPIC = "frame", "calibration"


class FrameSpool:
    def __init__(self, path: str | Path, rig: Rig, max_bytes: int):
        self.path = Path(path)
        if self.path.exists():
            raise FileExistsError(f"{self.path}: already exists")
        self.max_bytes = max_bytes
        self.bytes_written = 0
        self.frames_written = 0
        self.frames_refused = 0
        self._writer = new_writer(self.path, "mcap", compress=False)
        self._writer.open()
        store = rosmsg.typestore()
        self._frames = self._writer.add_connection(FRAME_TOPIC, RIG_FRAME_TYPE, typestore=store)
        calibration = self._writer.add_connection(CALIBRATION_TOPIC, STRING_TYPE, typestore=store)
        self._writer.write(calibration, 0, rosmsg.serialize(rosmsg.string_msg(rig.to_yaml())))

    def write(self, stamp_ns: int, cdr: bytes) -> bool:
        """Keep one frame's message; False (counted) when the bound is reached."""
        if self.bytes_written + len(cdr) > self.max_bytes:
            self.frames_refused += 1
            return False
        self._writer.write(self._frames, stamp_ns, cdr)
        hand_to_os(self._writer)           # a tracker killed later keeps this frame
        self.bytes_written += len(cdr)
        self.frames_written += 1
        return True

    def close(self) -> None:
        self._writer.close()


def is_spool(path: str | Path) -> bool:
    path = Path(path)
    if not (path / "metadata.yaml").exists():
        return False
    with Reader(path) as reader:
        return {c.topic: c.msgtype for c in reader.connections} == {FRAME_TOPIC: RIG_FRAME_TYPE,
                                                                     CALIBRATION_TOPIC: STRING_TYPE}


def spool_source(path: str | Path) -> FrameSource:
    """The spooled frames in stamp order, each once (a frame the tracker got twice is not)."""
    path = Path(path)
    with Reader(path) as reader:
        calibration = [c for c in reader.connections if c.topic == CALIBRATION_TOPIC]
        text = next(rosmsg.deserialize(data, STRING_TYPE).data for _, _, data in reader.messages(calibration))
        count = sum(c.msgcount for c in reader.connections if c.topic == FRAME_TOPIC)
    rig = Rig.from_yaml(text)

    def frames() -> Iterator[RigFrameData]:
        seen: set[int] = set()
        with Reader(path) as reader:
            connections = [c for c in reader.connections if c.topic == FRAME_TOPIC]
            for _, _, data in reader.messages(connections):
                frame, _ = rosmsg.rig_frame_from_msg(rosmsg.deserialize(data, RIG_FRAME_TYPE), rig)
                if frame.index not in seen:
                    seen.add(frame.index)
                    yield frame
    return FrameSource(rig, frames, count, f"spool {path}")
