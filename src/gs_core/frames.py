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
    station: int = 0           # a survey's station the rig stood at (a change: the base moved)
    T_odom_base: np.ndarray | None = None      # the base odometry (odom <- mount) then, when known


# No RGB-D camera runs near this: a frame whose index is further from a known frame's than
# this rate allows over the time between their stamps is not of the same sequence.
MAX_PLAUSIBLE_FRAME_RATE_HZ = 1000.0


def sequence_mismatch(index: int, timestamp: float, known: dict[int, float]) -> str | None:
    """Why frame (index, timestamp) cannot belong to the sequence whose frames `known` holds
    (index -> stamp in seconds), or None. Checked against the known frames nearest in index
    on either side: a later index must have a later stamp, and the index gap must fit the
    stamp gap at MAX_PLAUSIBLE_FRAME_RATE_HZ. A copy of a frame under a far index (one
    forged message that would otherwise own the sequence's future) fails both."""
    if not known or index in known:
        return None
    lower = max((i for i in known if i < index), default=None)
    upper = min((i for i in known if i > index), default=None)
    for neighbour in (lower, upper):
        if neighbour is None:
            continue
        index_gap, stamp_gap = index - neighbour, timestamp - known[neighbour]
        if stamp_gap * index_gap <= 0:
            return (f"frame {index} stamped {timestamp:.3f} s is not on the same side of frame {neighbour} "
                    f"({known[neighbour]:.3f} s) in time as in index")
        if abs(index_gap) > MAX_PLAUSIBLE_FRAME_RATE_HZ * abs(stamp_gap) + 1:
            return (f"frame {index} is {abs(index_gap)} frames from frame {neighbour} but only "
                    f"{abs(stamp_gap):.3f} s apart")
    return None
