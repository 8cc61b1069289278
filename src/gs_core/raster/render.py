"""render(): every camera of a rig frame from one rig pose, on a chosen backend."""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import torch

from ..rig import CameraModel
from . import cpu_backend, cuda_backend
from .camera import Intrinsics, rig_view_matrices
from .reference import rasterize_reference

BACKENDS = ("auto", "cpu", "reference", "gsplat")


class Gaussians(NamedTuple):
    """Renderable Gaussians, activated: one dtype and device for all four."""
    means: torch.Tensor      # (N, 3) world frame
    scales: torch.Tensor     # (N,) standard deviation, same unit as means
    colors: torch.Tensor     # (N, 3)
    opacities: torch.Tensor  # (N,) in [0, 1]


@dataclass(frozen=True)
class RenderOutput:
    color: torch.Tensor       # (H, W, 3) sum_i w_i c_i, no background
    depth: torch.Tensor       # (H, W) sum_i w_i z_i: not normalised by the silhouette
    silhouette: torch.Tensor  # (H, W) accumulated alpha, 1 - final transmittance


def select_backend(backend: str, device: torch.device) -> str:
    """The backend that will run: 'auto' is gsplat on CUDA and the compiled kernel on the CPU.

    A gsplat that cannot run (not installed, broken, or CPU tensors) falls back, with a
    warning, to the compiled kernel on the CPU or the reference on CUDA.
    """
    if backend not in BACKENDS:
        raise ValueError(f"unknown rasterizer backend {backend!r}; choose from {BACKENDS}")
    on_cuda = device.type == "cuda"
    if backend in ("auto", "gsplat"):
        if on_cuda:
            module, reason = cuda_backend.gsplat_status()
            if module is not None:
                return "gsplat"
            warnings.warn(f"{reason}; rendering with the pure-PyTorch reference rasterizer "
                          "instead (slow; install gsplat for CUDA rendering)", RuntimeWarning)
            return "reference"
        if backend == "gsplat":
            warnings.warn("gsplat has no CPU path; rendering these CPU tensors with the compiled "
                          "CPU rasterizer instead", RuntimeWarning)
        return "cpu"
    if backend == "cpu" and on_cuda:
        raise ValueError("backend 'cpu' needs CPU tensors; move the map to the CPU or use 'auto'")
    return backend


def _as_gaussians(source) -> Gaussians:
    gaussians = source.activated() if hasattr(source, "activated") else Gaussians(*source)
    n = gaussians.means.shape[0]
    shapes = {"means": (n, 3), "scales": (n,), "colors": (n, 3), "opacities": (n,)}
    for name, expected in shapes.items():
        actual = tuple(getattr(gaussians, name).shape)
        if actual != expected:
            raise ValueError(f"Gaussians.{name} must have shape {expected}, got {actual}")
    return gaussians


def render(gaussians, cameras: Sequence[CameraModel], T_world_rig: np.ndarray | torch.Tensor,
           pose_delta: torch.Tensor | None = None, mask: torch.Tensor | None = None,
           backend: str = "auto", *, near: float = 0.01, far: float = 100.0,
           eps2d: float = 0.3) -> list[RenderOutput]:
    """Render `gaussians` (a GaussianMap or Gaussians) into each camera of the rig.

    Camera c sees the world from T_world_rig @ se3_exp(pose_delta) @ c.T_base_cam (see
    camera.py for the perturbation convention; pose_delta None means zero). Gradients reach
    the Gaussians' tensors and pose_delta (and T_world_rig if it is a tensor that requires
    grad). mask: an (N,) bool tensor; only Gaussians where it is true are rendered, without
    copying the map (the gsplat backend gathers them). Lower resolutions: pass
    camera.scaled_cameras(cameras, factor). near / far cull Gaussian centres by camera depth;
    eps2d is the screen-space dilation (pixels^2) that keeps tiny splats visible.
    """
    g = _as_gaussians(gaussians)
    device, dtype = g.means.device, g.means.dtype
    if mask is not None and (mask.dtype != torch.bool or tuple(mask.shape) != (g.means.shape[0],)):
        raise ValueError(f"mask must be a ({g.means.shape[0]},) bool tensor, got "
                         f"{mask.dtype} {tuple(mask.shape)}")
    chosen = select_backend(backend, device)
    viewmats = rig_view_matrices(T_world_rig, cameras, pose_delta, dtype, device)
    intrinsics = [Intrinsics.of(cam) for cam in cameras]
    if chosen == "gsplat":
        images = cuda_backend.rasterize_gsplat(*g, viewmats, intrinsics, mask, near, far, eps2d)
    else:
        rasterize = cpu_backend.rasterize_cpu if chosen == "cpu" else rasterize_reference
        images = [rasterize(*g, viewmats[c], intr, mask, near, far, eps2d)
                  for c, intr in enumerate(intrinsics)]
    return [RenderOutput(*image) for image in images]
