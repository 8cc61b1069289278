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
