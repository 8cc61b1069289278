"""Rig sequences as frame sources: the simulator and dataset folders (bags: gs_conversions.sources)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .frames import RigFrameData
from .rig import Rig


@dataclass
class FrameSource:
    rig: Rig
    frames: Callable[[], Iterator[RigFrameData]]   # a fresh iterator per call (for --loop)
    length: int | None
    description: str
    # The base odometry's pose of the rig's mount during this turn (odom <- base), where a
    # robot carried the rig here and reported it: a survey's prior for the station.
    T_odom_base: np.ndarray | None = None


def simulated(scene: str = "room", deg: float = 3.0, noise: str | None = None, frames: int | None = None,
              width: int = 320, height: int = 240, seed: int = 0, **sim_options) -> FrameSource:
    """`sim_options`: any other SimConfig field (depth_noise, encoder_scale, base_creep, rig_spacing, ...)."""
    from .sim import RigSimulator, SimConfig     # imported late: it starts an EGL context
    simulator = RigSimulator(SimConfig(scene=scene, deg_per_frame=deg, noise=noise, frames=frames,
                                       width=width, height=height, seed=seed, **sim_options))
    label = f"sim {scene}{deg:g}{noise or ''} {width}x{height}" + "".join(
        f" {key}={value}" for key, value in sorted(sim_options.items()))
    return FrameSource(simulator.rig, simulator.frames, simulator.num_frames, label, simulator.T_odom_base)


def dataset_source(path: str | Path) -> FrameSource:
    """A dataset folder (rig.yaml and per-camera TUM lists); a bag is gs_conversions.sources.from_path's."""
    from .dataset import Dataset
    dataset = Dataset(path)
    return FrameSource(dataset.rig, dataset.__iter__, len(dataset), f"dataset {path}", dataset.T_odom_base)


def check_one_rig(sources: list[FrameSource]) -> None:
    """ValueError unless every source is of the same rig's cameras."""
    names = [tuple(source.rig.camera_names) for source in sources]
    if len(set(names)) > 1:
        raise ValueError("the stations' rigs differ (cameras " + "; ".join(", ".join(n) for n in names)
                         + "): a survey is one rig carried from station to station")


def survey_source(sources: list[FrameSource]) -> FrameSource:
    """A survey's stations as one stream (a replay over DDS): each source's frames in turn,
    numbered on from station to station (as a replay numbers them), with their station (0,
    1, ...) and the base odometry its source has. The rig is the first station's."""
    check_one_rig(sources)

    def frames() -> Iterator[RigFrameData]:
        index = 0
        for station, source in enumerate(sources):
            for frame in source.frames():
                frame.index, frame.station, frame.T_odom_base = index, station, source.T_odom_base
                index += 1
                yield frame
    lengths = [source.length for source in sources]
    return FrameSource(sources[0].rig, frames, None if None in lengths else sum(lengths),
                       " + ".join(source.description for source in sources), sources[0].T_odom_base)
