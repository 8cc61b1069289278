"""Differentiable rasterization of isotropic 3D Gaussians for RGB-D rig frames.

Backends: 'cpu' (compiled C++ kernel, built by `python -m gs_core.raster.build`),
'reference' (pure PyTorch, the specification the others are tested against) and 'gsplat'
(CUDA, optional); 'auto' picks by device.
"""
from .camera import Intrinsics, rig_view_matrices, scaled_cameras, se3_exp
from .cpu_backend import RasterizerNotBuilt
from .render import BACKENDS, Gaussians, RenderOutput, render, select_backend

__all__ = ["BACKENDS", "Gaussians", "Intrinsics", "RasterizerNotBuilt", "RenderOutput", "render",
           "rig_view_matrices", "scaled_cameras", "se3_exp", "select_backend"]
