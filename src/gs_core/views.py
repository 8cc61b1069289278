"""Observed camera views as tensors, and their image pyramids.

Pyramid levels are box averages by an integer factor, which is exactly what
CameraModel.scaled() assumes of pixel centres. Depth is averaged over valid readings only,
and a box that straddles a depth edge (spread above `edge_ratio` of its mean) is marked
missing: an average across an edge is a surface that does not exist.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from .frames import CameraImage, RigFrameData
from .image_time import image_camera
from .rig import CameraModel, Rig
from .vignetting import falloff


@dataclass
class View:
    camera: CameraModel
    color: torch.Tensor        # (H, W, 3) float in [0, 1]
    depth: torch.Tensor        # (H, W) metres, 0 = missing


def view_of(camera: CameraModel, image: CameraImage, device: torch.device, max_depth: float = 1e9) -> View:
    color = torch.as_tensor(image.rgb, device=device, dtype=torch.float32) / 255.0
    if any(camera.vignetting):               # the scene's brightness, not the lens's falloff
        color = color / torch.as_tensor(falloff(camera), device=device, dtype=torch.float32)[..., None]
    if image.exposure is not None:          # in the map's brightness (gs_core.exposure)
        gain, bias = image.exposure
        color = (color - bias) / gain
    depth = torch.as_tensor(np.nan_to_num(image.depth, nan=0.0, posinf=0.0, neginf=0.0), device=device,
                            dtype=torch.float32)
    depth = torch.where((depth > 0) & (depth <= max_depth), depth, torch.zeros_like(depth))
    return View(camera, color, depth)


def frame_views(rig: Rig, frame: RigFrameData, device: torch.device, max_depth: float,
                names: list[str] | None = None) -> dict[str, View]:
    """The frame's cameras (all, or `names`) as views on `device`, each at its image's time."""
    return {name: view_of(image_camera(rig, frame, name), image, device, max_depth)
            for name, image in frame.images.items() if names is None or name in names}


def downsample(view: View, factor: int, edge_ratio: float = 0.05) -> View:
    if factor == 1:
        return view
    cam = view.camera
    H, W = cam.height // factor, cam.width // factor
    if H == 0 or W == 0:
        raise ValueError(f"camera {cam.name} of {cam.width}x{cam.height} cannot shrink by {factor}")
    crop_h, crop_w = H * factor, W * factor
    color = view.color[:crop_h, :crop_w].reshape(H, factor, W, factor, 3).mean(dim=(1, 3))
    depth = view.depth[:crop_h, :crop_w].reshape(H, factor, W, factor)
    valid = depth > 0
    count = valid.sum(dim=(1, 3))
    mean = depth.sum(dim=(1, 3)) / count.clamp(min=1)
    spread = torch.where(valid, depth, mean[:, None, :, None]).amax(dim=(1, 3)) - \
        torch.where(valid, depth, mean[:, None, :, None]).amin(dim=(1, 3))
    keep = (count * 2 >= factor * factor) & (spread <= edge_ratio * mean)
    # The crop keeps pixel centres aligned with the scaled intrinsics of the full image.
    scaled = dataclasses.replace(cam, width=W, height=H, K=_scaled_K(cam, factor))
    return View(scaled, color, torch.where(keep, mean, torch.zeros_like(mean)))


def _scaled_K(cam: CameraModel, factor: int) -> np.ndarray:
    K = cam.K.copy()
    K[0, 0] /= factor
    K[1, 1] /= factor
    K[0, 2] = (cam.cx + 0.5) / factor - 0.5
    K[1, 2] = (cam.cy + 0.5) / factor - 0.5
    return K
