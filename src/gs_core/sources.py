"""Open a rig sequence from wherever it lives: the simulator, a dataset folder or a bag."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from .frames import RigFrameData
from .rig import Rig


@dataclass
class FrameSource:
    rig: Rig
    frames: Callable[[], Iterator[RigFrameData]]   # a fresh iterator per call (for --loop)
    length: int | None
    description: str


def simulated(scene: str = "room", deg: float = 3.0, noise: str | None = None, frames: int | None = None,
              width: int = 320, height: int = 240, seed: int = 0, **sim_options) -> FrameSource:
    """`sim_options`: any other SimConfig field (depth_noise, encoder_scale, base_creep, rig_spacing, ...)."""
    from .sim import RigSimulator, SimConfig     # imported late: it starts an EGL context
    simulator = RigSimulator(SimConfig(scene=scene, deg_per_frame=deg, noise=noise, frames=frames,
                                       width=width, height=height, seed=seed, **sim_options))
    label = f"sim {scene}{deg:g}{noise or ''} {width}x{height}" + "".join(
        f" {key}={value}" for key, value in sorted(sim_options.items()))
    return FrameSource(simulator.rig, simulator.frames, simulator.num_frames, label)


def from_path(path: str | Path) -> FrameSource:
    """A dataset folder (has rig.yaml) or a rosbag2 bag (a folder with metadata.yaml, or a file)."""
    path = Path(path)
    if (path / "rig.yaml").exists():
        from .dataset import Dataset
        dataset = Dataset(path)
        return FrameSource(dataset.rig, dataset.__iter__, len(dataset), f"dataset {path}")
    from .bagio import RigBag
    bag = RigBag(path)

    def frames() -> Iterator[RigFrameData]:
        yield from bag.frames()

    count = bag.topic_summary().get(bag.topics.color(bag.rig.camera_names[0]), (None, None))[1]
    return FrameSource(bag.rig, frames, count, f"bag {path}")
