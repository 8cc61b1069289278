"""Synthetic RGB-D sequences of the rotating three-camera rig, with exact ground truth.

Two closed, textured rooms after ICL-NUIM (`room`, a living room; `office`) are rendered
headlessly with OpenGL (moderngl on EGL). Depth is exact metric z in each camera's
optical frame and matches the rig's pinhole K to the pixel-centre convention; shading is
view-independent, so a surface point has one colour in every view.

Public API::

    SimConfig(scene="room", deg_per_frame=3.0, noise=None, frames=None,
              width=320, height=240, seed=0)
        .num_frames          # frames, or ceil(370 / deg_per_frame) + 1 when frames is None

    RigSimulator(config: SimConfig | None = None)     # also a context manager
        .config, .scene (scenes.Scene), .num_frames
        .rig                 # default_rig(width, height), rate set to deg_per_frame * 30 Hz
        .T_world_base        # 4x4, where the rig stands in the scene
        .frames() -> Iterator[RigFrameData]
        .frame(index) -> RigFrameData
        .render(camera: CameraModel, T_world_cam) -> CameraImage    # noise-free
        .nominal_angle(index) -> float (rad), .timestamp(index) -> float (s)
        .close()

    SCENES, NOISE_MODELS     # the accepted names

Each `RigFrameData` carries index, timestamp (1700000000.0 + index / 30), the nominal
encoder angle index * deg_per_frame (rad), one `CameraImage` per camera (rgb uint8,
depth float32 metres, 0 = missing) and `T_world_rig_gt`, the true rig pose: rendering
each camera at `T_world_rig_gt @ cam.T_base_cam` gives the clean images exactly.
With `noise="n1"` (see `noise`) the true pose wobbles about the nominal one and depth
and colour carry Kinect-like noise; the same seed gives bit-identical output, and
frame(i) is the same whether reached by frames() or directly.

All simulators share one GL context, made current for each call under a lock, so they
may be used from any thread (calls are serialised).
"""
from .scenes import SCENES
from .simulator import NOISE_MODELS, RigSimulator, SimConfig

__all__ = ["NOISE_MODELS", "SCENES", "RigSimulator", "SimConfig"]
