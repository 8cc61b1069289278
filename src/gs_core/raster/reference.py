"""Pure-PyTorch rasterizer: the specification the fast backends are tested against.

Every visible Gaussian is evaluated densely at every pixel of a block of pixels, composited
in depth order with cumulative products, and differentiated by autograd. The only shortcut
is exact: a block only looks at the Gaussians whose 3-sigma bounding box touches it.

Rendering rule: a Gaussian covers a pixel centre when its Mahalanobis distance q under the
projected covariance (EWA: s^2 J J^T + eps2d I) is at most 9 and
alpha = min(0.99, opacity * exp(-q/2)) >= 1/255. Pixels composite the covering Gaussians
front to back by camera depth (ties by index) and stop before the first Gaussian that would
leave a transmittance below 1e-4. Outputs: colour sum_i w_i c_i, depth sum_i w_i z_i (not
normalised, as SplaTAM) and silhouette 1 - prod_i (1 - alpha_i), with w_i = alpha_i T_i.
"""
from __future__ import annotations

import torch

from .camera import Intrinsics

CUTOFF = 9.0             # squared Mahalanobis radius of the 3-sigma ellipse
MIN_ALPHA = 1.0 / 255.0
MAX_ALPHA = 0.99
MIN_TRANSMITTANCE = 1e-4
MARGIN_PX = 1.0          # slack on the block culling bounds only; never changes the result


def jacobian_limits(intr: Intrinsics) -> tuple[float, float, float, float]:
    """(x_pos, x_neg, y_pos, y_neg): x/z and y/z are clamped to the image plus 15% of its size
    when evaluating the projection's Jacobian, so Gaussians far outside the view stay small."""
    return ((intr.width - 0.5 - intr.cx) / intr.fx + 0.15 * intr.width / intr.fx,
            (intr.cx + 0.5) / intr.fx + 0.15 * intr.width / intr.fx,
            (intr.height - 0.5 - intr.cy) / intr.fy + 0.15 * intr.height / intr.fy,
            (intr.cy + 0.5) / intr.fy + 0.15 * intr.height / intr.fy)


def _project(p, scales, intr: Intrinsics, eps2d: float):
    """Camera-frame centres p (in front of the camera) -> pixel centre, depth, 2D covariance."""
    x, y, z = p.unbind(-1)
    xn, yn = x / z, y / z
    x_pos, x_neg, y_pos, y_neg = jacobian_limits(intr)
    xh, yh = xn.clamp(-x_neg, x_pos), yn.clamp(-y_neg, y_pos)
    s2_z2 = (scales / z) ** 2
    A = s2_z2 * intr.fx ** 2 * (1 + xh ** 2) + eps2d
    B = s2_z2 * intr.fx * intr.fy * xh * yh
    C = s2_z2 * intr.fy ** 2 * (1 + yh ** 2) + eps2d
    det = A * C - B * B
    u, v = intr.fx * xn + intr.cx, intr.fy * yn + intr.cy
    return u, v, z, A, B, C, det


def _composite(px, py, u, v, ca, cb, cc, opacities, values):
    """Front-to-back compositing of depth-sorted Gaussians at pixels (px, py).

    values: (M, K) per-Gaussian quantities to blend (rgb and depth). Returns the (P, K)
    blends and the (P,) silhouette.
    """
    dx = px[:, None] - u[None, :]
    dy = py[:, None] - v[None, :]
    q = ca * dx * dx + 2 * cb * dx * dy + cc * dy * dy
    alpha = torch.clamp(opacities * torch.exp(-0.5 * q), max=MAX_ALPHA)
    alpha = torch.where((q <= CUTOFF) & (alpha >= MIN_ALPHA), alpha, torch.zeros_like(alpha))
    kept = torch.cumprod(1 - alpha, dim=1) >= MIN_TRANSMITTANCE
    alpha = torch.where(kept, alpha, torch.zeros_like(alpha))
    keep = torch.cumprod(1 - alpha, dim=1)
    trans = torch.cat([torch.ones_like(keep[:, :1]), keep[:, :-1]], dim=1)
    blended = (alpha * trans) @ values
    return blended, 1 - keep[:, -1]


def rasterize_reference(means: torch.Tensor, scales: torch.Tensor, colors: torch.Tensor,
                        opacities: torch.Tensor, viewmat: torch.Tensor, intr: Intrinsics,
                        mask: torch.Tensor | None = None, near: float = 0.01, far: float = 100.0,
                        eps2d: float = 0.3, block: int = 16):
    """Render one camera; returns (color (H, W, 3), depth (H, W), silhouette (H, W)).

    viewmat: (3, 4) world-to-camera [R | t]. block: side of the square pixel blocks that
    are composited at once (memory grows with block^2 times the Gaussians touching a block).
    """
    dtype, device = means.dtype, means.device
    H, W = intr.height, intr.width
    usable = (torch.isfinite(means).all(1) & torch.isfinite(scales) & torch.isfinite(colors).all(1)
              & torch.isfinite(opacities) & (opacities >= MIN_ALPHA))
    if mask is not None:
        usable &= mask
    idx = usable.nonzero().squeeze(1)
    # Cull by depth before projecting: dividing by z ~ 0 would put NaNs into the gradients.
    p = means[idx] @ viewmat[:, :3].T + viewmat[:, 3]
    in_range = ((p[:, 2] > near) & (p[:, 2] < far)).nonzero().squeeze(1)
    idx, p = idx[in_range], p[in_range]
    u, v, z, A, B, C, det = _project(p, scales[idx], intr, eps2d)
    visible = ((det > 0) & torch.isfinite(det) & torch.isfinite(u) & torch.isfinite(v)).nonzero().squeeze(1)
    order = visible[torch.sort(z.detach()[visible], stable=True).indices]
    u, v, z, A, B, C, det = (t[order] for t in (u, v, z, A, B, C, det))
    idx = idx[order]
    ca, cb, cc = C / det, -B / det, A / det
    o = opacities[idx]
    values = torch.cat([colors[idx], z[:, None]], dim=1)
    rx = torch.sqrt(CUTOFF * A.detach()) + MARGIN_PX
    ry = torch.sqrt(CUTOFF * C.detach()) + MARGIN_PX
    ud, vd = u.detach(), v.detach()

    rows = []
    for y0 in range(0, H, block):
        y1 = min(y0 + block, H)
        row = []
        for x0 in range(0, W, block):
            x1 = min(x0 + block, W)
            near_block = ((ud + rx >= x0) & (ud - rx <= x1 - 1) & (vd + ry >= y0) & (vd - ry <= y1 - 1))
            sel = near_block.nonzero().squeeze(1)
            if sel.numel() == 0:
                row.append(torch.zeros(y1 - y0, x1 - x0, 5, dtype=dtype, device=device))
                continue
            py, px = torch.meshgrid(torch.arange(y0, y1, dtype=dtype, device=device),
                                    torch.arange(x0, x1, dtype=dtype, device=device), indexing="ij")
            blended, sil = _composite(px.reshape(-1), py.reshape(-1), u[sel], v[sel], ca[sel],
                                      cb[sel], cc[sel], o[sel], values[sel])
            row.append(torch.cat([blended, sil[:, None]], dim=1).reshape(y1 - y0, x1 - x0, 5))
        rows.append(torch.cat(row, dim=1))
    image = torch.cat(rows, dim=0)
    return image[..., :3], image[..., 3], image[..., 4]
