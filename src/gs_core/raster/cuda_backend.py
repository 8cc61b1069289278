"""gsplat (CUDA only, optional) behind the same interface as the other backends.

gsplat follows its own rules where ours are a choice: alpha clamps at 0.999 rather than
0.99, the footprint is cut by its 3-sigma tiles rather than the 3-sigma ellipse, and the
transmittance test is "<= 1e-4". Renders therefore agree with the reference to within those
edge effects, not exactly. gsplat puts pixel centres at half-integers, ours at integers,
hence the half-pixel shift of the principal point.
"""
from __future__ import annotations

import functools

import torch

from .camera import Intrinsics


@functools.cache
def gsplat_status() -> tuple[object | None, str]:
    """(the gsplat module or None, why not)."""
    try:
        import gsplat
    except Exception as exc:  # a broken CUDA build raises more than ImportError
        return None, f"gsplat cannot be imported ({type(exc).__name__}: {exc})"
    if not hasattr(gsplat, "rasterization"):
        return None, f"gsplat {getattr(gsplat, '__version__', '?')} has no rasterization()"
    return gsplat, ""


def rasterize_gsplat(means: torch.Tensor, scales: torch.Tensor, colors: torch.Tensor,
                     opacities: torch.Tensor, viewmats: torch.Tensor, intrinsics: list[Intrinsics],
                     mask: torch.Tensor | None, near: float, far: float, eps2d: float):
    """Render all cameras; viewmats (C, 3, 4). Returns [(color, depth, silhouette)] per camera.

    gsplat computes in float32; other dtypes are converted there and back.
    """
    gsplat, reason = gsplat_status()
    if gsplat is None:
        raise RuntimeError(reason)
    out_dtype, dtype = means.dtype, torch.float32
    if mask is not None:
        keep = mask.nonzero().squeeze(1)
        means, scales, colors, opacities = means[keep], scales[keep], colors[keep], opacities[keep]
    means, scales, colors, opacities, viewmats = (
        t.to(dtype) for t in (means, scales, colors, opacities, viewmats))
    n, device = means.shape[0], means.device
    if n == 0:
        return [(torch.zeros(i.height, i.width, 3, device=device, dtype=out_dtype),
                 torch.zeros(i.height, i.width, device=device, dtype=out_dtype),
                 torch.zeros(i.height, i.width, device=device, dtype=out_dtype)) for i in intrinsics]
    quats = torch.zeros(n, 4, device=device, dtype=dtype)
    quats[:, 0] = 1.0
    scales3 = scales[:, None].expand(n, 3).contiguous()
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], device=device, dtype=dtype).expand(len(intrinsics), 1, 4)
    views = torch.cat([viewmats, bottom], dim=1)
    Ks = torch.zeros(len(intrinsics), 3, 3, device=device, dtype=dtype)
    for c, intr in enumerate(intrinsics):
        Ks[c] = torch.tensor([[intr.fx, 0.0, intr.cx + 0.5], [0.0, intr.fy, intr.cy + 0.5],
                              [0.0, 0.0, 1.0]], dtype=dtype)
    results: list = [None] * len(intrinsics)
    sizes = sorted({(intr.width, intr.height) for intr in intrinsics})
    for width, height in sizes:
        group = [c for c, intr in enumerate(intrinsics) if (intr.width, intr.height) == (width, height)]
        rendered, alphas, _ = gsplat.rasterization(
            means, quats, scales3, opacities, colors, views[group], Ks[group], width, height,
            near_plane=near, far_plane=far, eps2d=eps2d, render_mode="RGB+D", packed=False,
            rasterize_mode="classic")
        for row, c in enumerate(group):
            results[c] = tuple(t.to(out_dtype) for t in (
                rendered[row, ..., :3], rendered[row, ..., 3], alphas[row, ..., 0]))
    return results
