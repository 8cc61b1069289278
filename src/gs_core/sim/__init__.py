"""Synthetic RGB-D sequences of the rotating three-camera rig, with exact ground truth.

Two closed, textured rooms after ICL-NUIM (`room`, a living room; `office`) and a third
unlike them (`workshop`) are rendered headlessly with OpenGL (moderngl on EGL). Depth is exact metric z in each camera's
optical frame and matches the rig's pinhole K to the pixel-centre convention; shading is
view-independent, so a surface point has one colour in every view.

Public API::

    SimConfig(scene="room", deg_per_frame=3.0, noise=None, frames=None,
              width=320, height=240, seed=0,
              depth_noise=None, encoder_scale=None, encoder_slip=None, base_creep=None,
              rig_spacing=0.10, rig_pitch_deg=35.0, rig_arm=0.08)
        .num_frames          # frames, or ceil(370 / deg_per_frame) + 1 when frames is None
        .variant             # the noise variant (NOISE_VARIANTS) with the overrides applied

    RigSimulator(config: SimConfig | None = None)     # also a context manager
        .config, .scene (scenes.Scene), .num_frames
        .rig                 # default_rig(width, height, spacing, pitch, arm), rate set to deg_per_frame * 30 Hz
        .T_world_base        # 4x4, where the rig stands in the scene (as calibrated)
        .base_pose(index)    # where it really stands at frame index (differs with base_creep)
        .frames() -> Iterator[RigFrameData]
        .frame(index) -> RigFrameData
        .render(camera: CameraModel, T_world_cam) -> CameraImage    # noise-free
        .nominal_angle(index) -> float (rad): the commanded angle
        .encoder_angle(index) -> float (rad): the reading, with encoder_scale and encoder_slip
        .timestamp(index) -> float (s)
        .close()

    SCENES, NOISE_MODELS, DEPTH_NOISE_MODELS     # the accepted names (choices: the names alone)

Each `RigFrameData` carries index, timestamp (1700000000.0 + index / 30), the encoder
angle (index * deg_per_frame in rad, times encoder_scale, plus a slip from its frame on), one
`CameraImage` per camera (rgb uint8, depth float32 metres, 0 = missing) and `T_world_rig_gt`,
the true rig pose: rendering each camera at `T_world_rig_gt @ cam.T_base_cam` gives the clean images exactly.
With `noise="n1"` (see `noise`) the true pose wobbles about the nominal one and depth
and colour carry Kinect-like noise; `noise="n2"` adds a 0.5 % encoder scale error and a
base creeping 5 mm / 0.2 deg per turn (`drift`); `depth_noise="kinect-disparity"` swaps
the depth model for `disparity`'s. The same seed gives bit-identical output, frame(i) is
the same whether reached by frames() or directly, and with no option given a sequence is
what it was before the options existed.

All simulators share one GL context, made current for each call under a lock, so they
may be used from any thread (calls are serialised).
"""
import importlib

# Loaded on first use: the renderer and the scenes' textures take a while to import, and the
# names alone (gs_core.sim.choices) are wanted where no sequence is rendered (the CLI's parser).
_EXPORTS = {"SCENES": "scenes", "DEPTH_NOISE_MODELS": "simulator", "NOISE_MODELS": "simulator",
            "NOISE_VARIANTS": "simulator", "RigSimulator": "simulator", "SimConfig": "simulator"}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
