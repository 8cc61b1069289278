"""The compiled CPU rasterizer (cpu_kernel.cpp) behind torch autograd."""
from __future__ import annotations

import functools
import importlib.util

import torch
from torch.autograd.function import once_differentiable

from .camera import Intrinsics


class RasterizerNotBuilt(RuntimeError):
    """The compiled CPU rasterizer is missing or was built from another source version."""


@functools.cache
def load_extension():
    from . import build  # not at import time: `python -m gs_core.raster.build` imports this package

    path = build.module_path()
    if not path.exists():
        raise RasterizerNotBuilt(
            f"the compiled CPU rasterizer is not built for this source version (expected {path}); "
            "run `make setup` or `python -m gs_core.raster.build`, or pass backend='reference'")
    spec = importlib.util.spec_from_file_location(build.module_name(), path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, scales, colors, opacities, viewmat, mask, camera_args):
        color, depth, silhouette, *state = load_extension().forward(
            means, scales, colors, opacities, mask, viewmat, *camera_args, True)
        ctx.save_for_backward(means, scales, viewmat)
        ctx.state = state
        ctx.camera_args = camera_args
        return color, depth, silhouette

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_color, grad_depth, grad_silhouette):
        means, scales, viewmat = ctx.saved_tensors
        grads = load_extension().backward(
            means, scales, viewmat, *ctx.camera_args, *ctx.state, grad_color.contiguous(),
            grad_depth.contiguous(), grad_silhouette.contiguous())
        return (*grads, None, None)


def rasterize_cpu(means: torch.Tensor, scales: torch.Tensor, colors: torch.Tensor,
                  opacities: torch.Tensor, viewmat: torch.Tensor, intr: Intrinsics,
                  mask: torch.Tensor | None = None, near: float = 0.01, far: float = 100.0,
                  eps2d: float = 0.3):
    """Render one camera: (color (H, W, 3), depth (H, W), silhouette (H, W)); same rule and
    arguments as reference.rasterize_reference."""
    tensors = [t.contiguous() for t in (means, scales, colors, opacities, viewmat)]
    mask_arg = torch.empty(0, dtype=torch.bool) if mask is None else mask.contiguous()
    camera_args = (*intr.as_args(), float(near), float(far), float(eps2d))
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return _Rasterize.apply(*tensors, mask_arg, camera_args)
    means, scales, colors, opacities, viewmat = tensors
    return tuple(load_extension().forward(means, scales, colors, opacities, mask_arg, viewmat,
                                          *camera_args, False))
