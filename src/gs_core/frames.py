"""In-memory rig frames: what every source (simulator, dataset, bag, live topics) yields."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ImageTime:
    """When one image was exposed, and where the encoder stood then. Free-running cameras
    expose apart from one another (and a colour sensor apart from its depth sensor), so an
    image is rendered at the rig pose of its own stamp, not the frame's."""
    stamp: float               # seconds
    motor_angle: float         # rad at `stamp`; NaN when no encoder reading brackets it


@dataclass
class CameraImage:
    rgb: np.ndarray            # H x W x 3 uint8, RGB order
    depth: np.ndarray          # H x W float32 metres; 0 marks a missing measurement
    color_time: ImageTime | None = None    # None: exposed at the frame's own stamp (one trigger)
    depth_time: ImageTime | None = None
    # (gain, bias): rgb / 255 = gain * the map's colour + bias (gs_core.exposure); None: as recorded
    exposure: tuple[float, float] | None = None
    # True once the depth image is in the colour image's view (gs_core.image_time)
    depth_in_color_view: bool = False


@dataclass
class RigFrameData:
    index: int                 # position in the sequence, 0-based
    timestamp: float           # seconds: the reference camera's colour stamp
    motor_angle: float         # rad, as the encoder (or commanded rate) reports it
    images: dict[str, CameraImage] = field(default_factory=dict)
    T_world_rig_gt: np.ndarray | None = None   # 4x4 ground truth rig pose, when known
