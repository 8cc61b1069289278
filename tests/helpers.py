"""Small synthetic rig sequences for tests that must not depend on the simulator."""
from __future__ import annotations

import numpy as np

from gs_core.frames import CameraImage, RigFrameData
from gs_core.rig import Rig, default_rig


def synthetic_frames(rig: Rig, count: int = 4, seed: int = 0, with_truth: bool = True) -> list[RigFrameData]:
    rng = np.random.default_rng(seed)
    frames = []
    for index in range(count):
        images = {}
        for cam in rig.cameras:
            rgb = rng.integers(0, 256, (cam.height, cam.width, 3), dtype=np.uint8)
            depth = rng.uniform(0.4, 6.0, (cam.height, cam.width)).astype(np.float32)
            depth[0, :5] = 0.0                     # a few missing readings
            images[cam.name] = CameraImage(rgb, depth)
        angle = np.deg2rad(3.0) * index
        truth = rig.rig_pose(np.eye(4), angle) if with_truth else None
        frames.append(RigFrameData(index, 1_700_000_000.0 + index / 30.0, angle, images, truth))
    return frames


def small_rig() -> Rig:
    return default_rig(64, 48)
