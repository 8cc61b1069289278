"""In-memory rig frames: what every source (simulator, dataset, bag, live topics) yields."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraImage:
    rgb: np.ndarray            # H x W x 3 uint8, RGB order
    depth: np.ndarray          # H x W float32 metres; 0 marks a missing measurement


@dataclass
class RigFrameData:
    index: int                 # position in the sequence, 0-based
    timestamp: float           # seconds
    motor_angle: float         # rad, as the encoder (or commanded rate) reports it
    images: dict[str, CameraImage] = field(default_factory=dict)
    T_world_rig_gt: np.ndarray | None = None   # 4x4 ground truth rig pose, when known
