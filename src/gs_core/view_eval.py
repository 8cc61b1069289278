"""Rendering quality of a Gaussian map against the recorded views: PSNR, SSIM, depth L1.

A view is one camera of one rig frame. It is rendered from the rig pose the map was built
with (the SLAM estimate, since the map lives in the estimate's world frame) and compared
with what that camera recorded. Views of keyframes were optimised against; the other
views show how well the map generalises, so the summary keeps the two apart.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

from .exposure import fit_affine
from .frames import RigFrameData
from .image_time import depth_in_color_view, image_camera
from .metrics import depth_l1, lpips, lpips_available, psnr, ssim
from .raster import RenderOutput, render
from .rig import CameraModel, Rig
from .vignetting import falloff

CM_PER_M = 100.0


@dataclass(frozen=True)
class ViewScore:
    frame_index: int
    timestamp: float
    camera: str
    keyframe: bool | None     # None: no keyframe predicate was given
    psnr_db: float
    ssim: float
    depth_l1_cm: float        # NaN: the view has no valid depth reading
    lpips: float | None       # None: LPIPS not available (ViewEvaluation.lpips_note says why)
    # PSNR after the view's exposure (gain, bias: gs_core.exposure) is fitted to the render:
    # what the map scores once a camera's auto-exposure of that image is taken out.
    psnr_aligned_db: float | None = None


@dataclass(frozen=True)
class ViewEvaluation:
    views: list[ViewScore]
    lpips_note: str           # lpips_available()'s reason: which weights, or what is missing

    def summary(self) -> dict:
        """Means over all views, keyframe views, non-keyframe views and each camera's keyframe
        views (keyframe_<camera>): a group without
        views has None for its means; depth_l1_cm averages only views with valid depth."""
        groups = {"all": self.views,
                  "keyframe": [v for v in self.views if v.keyframe is True],
                  "non_keyframe": [v for v in self.views if v.keyframe is False]}
        # Per camera too: a baseline that maps one camera is compared on that camera.
        for camera in dict.fromkeys(v.camera for v in self.views):
            groups[f"keyframe_{camera}"] = [v for v in self.views if v.keyframe is True and v.camera == camera]
        return {name: _group_summary(views) for name, views in groups.items()}

    def as_dicts(self) -> list[dict]:
        return [asdict(view) for view in self.views]


def _group_summary(views: list[ViewScore]) -> dict:
    def mean(values: list[float | None]) -> float | None:
        measured = [v for v in values if v is not None and not np.isnan(v)]
        return float(np.mean(measured)) if measured else None

    return {"views": len(views),
            "psnr_db": mean([v.psnr_db for v in views]),
            "psnr_aligned_db": mean([v.psnr_aligned_db for v in views]),
            "ssim": mean([v.ssim for v in views]),
            "depth_l1_cm": mean([v.depth_l1_cm for v in views]),
            "lpips": mean([v.lpips for v in views])}


def render_views(gaussian_map, rig: Rig, T_world_rig: np.ndarray, camera_names: Sequence[str],
                 backend: str = "auto", frame: RigFrameData | None = None) -> dict[str, RenderOutput]:
    """The named cameras of the rig rendered from one rig pose, without gradients; with
    `frame`, each camera where it stood when that frame's image was exposed."""
    cameras = [rig.camera(name) if frame is None else image_camera(rig, frame, name) for name in camera_names]
    with torch.no_grad():
        outputs = render(gaussian_map, cameras, T_world_rig, backend=backend)
    return dict(zip(camera_names, outputs))


def _observed(frame: RigFrameData, camera: CameraModel, dtype: torch.dtype, device: torch.device
              ) -> tuple[torch.Tensor, torch.Tensor]:
    if camera.name not in frame.images:
        raise KeyError(f"frame {frame.index} has no image from camera {camera.name!r}")
    image = frame.images[camera.name]
    if image.rgb.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"frame {frame.index}, camera {camera.name!r}: image is "
                         f"{image.rgb.shape[1]}x{image.rgb.shape[0]}, the rig's camera "
                         f"{camera.width}x{camera.height}")
    rgb = np.asarray(image.rgb)
    rgb = rgb.astype(np.float64) / 255.0 if rgb.dtype == np.uint8 else rgb
    return (torch.as_tensor(rgb, dtype=dtype, device=device),
            torch.as_tensor(np.asarray(image.depth), dtype=dtype, device=device))


def score_view(rendered: RenderOutput, observed_rgb: torch.Tensor, observed_depth: torch.Tensor
               ) -> tuple[float, float, float, float | None]:
    """(PSNR dB, SSIM, depth L1 cm, LPIPS or None) of one rendered view against its recording.

    The rendered colour is clipped to [0, 1], as it would be displayed or saved: the
    renderer blends raw colours that optimisation may push slightly outside.
    """
    color = rendered.color.clamp(0.0, 1.0)
    return (float(psnr(color, observed_rgb)), float(ssim(color, observed_rgb)),
            float(depth_l1(rendered.depth, observed_depth)) * CM_PER_M, lpips(color, observed_rgb)[0])


def through_lens(output: RenderOutput, camera: CameraModel) -> RenderOutput:
    """The render as the camera records it: darkened towards the corners by its vignetting
    (the map holds the scene's brightness)."""
    if not any(camera.vignetting):
        return output
    lens = torch.as_tensor(falloff(camera), dtype=output.color.dtype, device=output.color.device)
    return RenderOutput(output.color * lens[..., None], output.depth, output.silhouette)


def aligned_psnr(rendered: RenderOutput, observed_rgb: torch.Tensor) -> float | None:
    """PSNR of the render with the view's affine exposure fitted (None: too few pixels to fit)."""
    color = rendered.color.clamp(0.0, 1.0)
    fit = fit_affine(color.mean(-1), observed_rgb.mean(-1), min_pixels=100)
    if fit is None:
        return None
    gain, bias = fit
    return float(psnr((gain * color + bias).clamp(0.0, 1.0), observed_rgb))


def evaluate_views(gaussian_map, rig: Rig, frames: Iterable[RigFrameData], poses,
                   camera_names: Sequence[str] | None = None, backend: str = "auto",
                   is_keyframe: Callable[[int], bool] | None = None) -> ViewEvaluation:
    """Score every camera view of `frames`, rendered from `poses` (one 4x4 T_world_rig per
    frame, in the map's world frame).

    frames may be a generator (e.g. over a Dataset), so long sequences need not be held in
    memory; a count that differs from the poses' raises ValueError. camera_names: the
    cameras to score (default: all of the rig's). is_keyframe: takes a frame index and says
    whether that frame was a keyframe (a set works as `keyframes.__contains__`); without it
    the views are not split.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4), got {poses.shape}")
    names = list(rig.camera_names if camera_names is None else camera_names)
    dtype, device = gaussian_map.means.dtype, gaussian_map.means.device
    views = []
    for frame, pose in zip(frames, poses, strict=True):
        frame = depth_in_color_view(rig, frame)
        keyframe = None if is_keyframe is None else bool(is_keyframe(frame.index))
        rendered = render_views(gaussian_map, rig, pose, names, backend, frame)
        for name in names:
            rendered[name] = through_lens(rendered[name], rig.camera(name))
            rgb, depth = _observed(frame, rig.camera(name), dtype, device)
            views.append(ViewScore(frame.index, frame.timestamp, name, keyframe,
                                   *score_view(rendered[name], rgb, depth), aligned_psnr(rendered[name], rgb)))
    return ViewEvaluation(views, lpips_available()[1])
