"""Open a rig sequence from wherever it lives: a dataset folder or a rosbag2 bag (the
simulator: gs_core.sources.simulated)."""
from __future__ import annotations

from pathlib import Path

from gs_core.rig import Rig
from gs_core.sources import FrameSource, dataset_source

from .bagio import BagError, bag_source
from .spool import is_spool, spool_source
from .topic_map import TopicMap


def from_path(path: str | Path, calibration: str | Path | Rig | None = None,
              topics: str | Path | TopicMap | None = None) -> FrameSource:
    """A dataset folder (has rig.yaml) or a rosbag2 bag (a folder with metadata.yaml, or a file).
    A bag takes a calibration (rig.yaml: extrinsics and motor axis, for a bag recorded without
    them) and a topic map (a parameters file saying which topic is which camera)."""
    path = Path(path)
    if (path / "rig.yaml").exists():
        if calibration is not None or topics is not None:
            raise BagError(f"{path}: a dataset has its own rig.yaml and topics; --calibration and --topics are "
                           f"for bags")
        return dataset_source(path)
    if calibration is None and topics is None and is_spool(path):
        return spool_source(path)
    if calibration is not None and not isinstance(calibration, Rig):
        calibration = Rig.load(calibration)
    if topics is not None and not isinstance(topics, TopicMap):
        topics = TopicMap.load(topics)
    return bag_source(path, calibration, topics)
