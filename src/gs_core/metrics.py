"""Image metrics: the one implementation behind the mapping loss, loop closure and evaluation.

Images are torch tensors in [0, 1], (H, W, C) or (H, W); SSIM also takes batches
(B, H, W, C). Every function is differentiable where that makes sense, so `1 - ssim(a, b)`
is the D-SSIM loss term.

Missing data is NaN, never 0: a mask that selects no pixel, or a depth image with no valid
reading, gives NaN, meaning "not measured". A 0 there would read as a perfect score. The
NaN comes from torch.where, so it carries no NaN gradient into a loss that leaves it out.

LPIPS is only computed when its network weights are already on disk (see
lpips_available); nothing here downloads anything.
"""
from __future__ import annotations

import functools
from pathlib import Path

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2      # (K1 L)^2 with L = 1: inputs are in [0, 1]
SSIM_C2 = 0.03 ** 2      # (K2 L)^2
SSIM_MARGIN = SSIM_WINDOW // 2


def masked_mean(values: torch.Tensor, mask: torch.Tensor | None,
                dims: tuple[int, ...] | None = None) -> torch.Tensor:
    """The mean of `values` where `mask` (broadcast to values) is true, over `dims`
    (all by default); NaN where the mask selects nothing."""
    if mask is None:
        mask = torch.ones_like(values, dtype=torch.bool)
    mask = mask.expand_as(values)
    dims = tuple(range(values.ndim)) if dims is None else dims
    total = torch.where(mask, values, torch.zeros_like(values)).sum(dim=dims)
    count = mask.sum(dim=dims).to(values.dtype)
    return torch.where(count > 0, total / count.clamp(min=1), torch.full_like(total, float("nan")))


def _as_mask(mask, shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
    mask = torch.as_tensor(mask, device=device)
    if mask.dtype != torch.bool:
        raise TypeError(f"mask must be boolean, got {mask.dtype}")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"mask must have shape {tuple(shape)}, got {tuple(mask.shape)}")
    return mask


def _spatial_shape(image: torch.Tensor) -> tuple[int, ...]:
    """(H, W), or (B, H, W) for a batch: the shape a pixel mask has."""
    return tuple(image.shape) if image.ndim == 2 else tuple(image.shape[:-1])


def _check_pair(a: torch.Tensor, b: torch.Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {tuple(a.shape)} and {tuple(b.shape)}")
    if not (a.is_floating_point() and b.is_floating_point()):
        raise TypeError(f"images must be floating point in [0, 1], got {a.dtype} and {b.dtype}")


# --- SSIM ---------------------------------------------------------------------------------
def gaussian_window(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The normalised 1D Gaussian (11 taps, sigma 1.5); the 2D window is its outer product."""
    x = torch.arange(SSIM_WINDOW, dtype=dtype, device=device) - SSIM_MARGIN
    g = torch.exp(-(x ** 2) / (2 * SSIM_SIGMA ** 2))
    return g / g.sum()


def _to_nchw(image: torch.Tensor) -> torch.Tensor:
    if image.ndim == 2:
        return image[None, None]
    if image.ndim == 3:
        return image.permute(2, 0, 1)[None]
    if image.ndim == 4:
        return image.permute(0, 3, 1, 2)
    raise ValueError(f"an image must be (H, W), (H, W, C) or (B, H, W, C), got {tuple(image.shape)}")


def _from_nchw(values: torch.Tensor, ndim: int) -> torch.Tensor:
    if ndim == 2:
        return values[0, 0]
    if ndim == 3:
        return values[0].permute(1, 2, 0)
    return values.permute(0, 2, 3, 1)


def _window_filter(x: torch.Tensor) -> torch.Tensor:
    """Gaussian-weighted local means of (B, K, H, W), valid region only (no padding): the
    window never leaves the image, as in Wang et al.'s reference code."""
    channels = x.shape[1]
    g = gaussian_window(x.dtype, x.device)
    x = F.conv2d(x, g.view(1, 1, -1, 1).expand(channels, 1, -1, 1), groups=channels)
    return F.conv2d(x, g.view(1, 1, 1, -1).expand(channels, 1, 1, -1), groups=channels)


def ssim_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-pixel, per-channel SSIM (Wang et al. 2004; 11x11 Gaussian window, sigma 1.5,
    C1 = 0.01^2, C2 = 0.03^2, population (co)variances).

    Only windows that lie inside the image are evaluated, so the map is the input cropped by
    SSIM_MARGIN (5) pixels on every side, in the input's layout: (H-10, W-10[, C]) or
    (B, H-10, W-10, C). Entry (i, j) belongs to image pixel (i + 5, j + 5).
    """
    _check_pair(a, b)
    if min(_spatial_shape(a)[-2:]) < SSIM_WINDOW:
        raise ValueError(f"SSIM needs images of at least {SSIM_WINDOW}x{SSIM_WINDOW} pixels, "
                         f"got {tuple(a.shape)}")
    x, y = _to_nchw(a), _to_nchw(b)
    channels = x.shape[1]
    # One filtering pass over all five moments instead of five convolutions.
    moments = _window_filter(torch.cat([x, y, x * x, y * y, x * y], dim=1))
    mu_x, mu_y, xx, yy, xy = moments.split(channels, dim=1)
    var_x = xx - mu_x * mu_x
    var_y = yy - mu_y * mu_y
    cov = xy - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * cov + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (var_x + var_y + SSIM_C2)
    return _from_nchw(numerator / denominator, a.ndim)


def ssim(a: torch.Tensor, b: torch.Tensor, mask=None) -> torch.Tensor:
    """Mean SSIM over pixels and channels: a 0-d tensor, or (B,) for a batch (B, H, W, C).

    mask: (H, W) (or (B, H, W) for a batch) bool; the mean covers the map entries whose
    window centre pixel is selected. NaN for an image whose mask selects no such pixel.

    One unmasked (H, W, C) pair of CPU images, of which only `a` may need a gradient (the
    mapping loss's case), goes to the compiled kernel (raster/ssim_kernel.cpp), which
    computes this same rule with its gradient in one pass, about 4x faster; everything else,
    or a tree whose kernels are not built, takes ssim_map.
    """
    if mask is None and _fused_ssim_applies(a, b):
        fused = _fused_ssim_module()
        if fused is not None:
            _check_pair(a, b)
            return _FusedSsim.apply(a, b, fused, torch.is_grad_enabled() and a.requires_grad)
    values = ssim_map(a, b)
    if mask is not None:
        m = SSIM_MARGIN
        mask = _as_mask(mask, _spatial_shape(a), a.device)[..., m:-m, m:-m]
        if a.ndim >= 3:
            mask = mask[..., None]
    per_image = tuple(range(1, values.ndim)) if a.ndim == 4 else None
    return masked_mean(values, mask, per_image)


def _fused_ssim_applies(a: torch.Tensor, b: torch.Tensor) -> bool:
    return (a.ndim == 3 and a.shape == b.shape and a.device.type == "cpu" and b.device.type == "cpu"
            and a.dtype == b.dtype and a.dtype in (torch.float32, torch.float64)
            and min(a.shape[:2]) >= SSIM_WINDOW and not b.requires_grad)


@functools.cache
def _fused_ssim_module():
    from .raster.cpu_backend import RasterizerNotBuilt, load_extension
    try:
        return load_extension()
    except RasterizerNotBuilt:
        return None


class _FusedSsim(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, b, module, with_grad):
        outputs = module.mean_ssim(a.contiguous(), b.contiguous(), with_grad)
        ctx.save_for_backward(outputs[1] if len(outputs) > 1 else None)
        return outputs[0]

    @staticmethod
    def backward(ctx, grad_value):
        (grad_a,) = ctx.saved_tensors
        return grad_value * grad_a, None, None, None


# --- PSNR and depth -----------------------------------------------------------------------
def psnr(a: torch.Tensor, b: torch.Tensor, mask=None, max_value: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB, a 0-d tensor, from the MSE over all elements (a
    batch is pooled into one MSE, which is not the mean of per-image PSNRs).

    mask: a pixel mask, (H, W) (or (B, H, W) for a batch) bool, applied to every channel.
    Identical images give +inf; an empty mask gives NaN.
    """
    _check_pair(a, b)
    if max_value <= 0:
        raise ValueError(f"max_value must be positive, got {max_value}")
    if mask is not None:
        mask = _as_mask(mask, _spatial_shape(a), a.device)
        if a.ndim >= 3:
            mask = mask[..., None]
    mse = masked_mean((a - b) ** 2, mask)
    return 10.0 * torch.log10(max_value ** 2 / mse)


def depth_l1(rendered: torch.Tensor, observed: torch.Tensor, mask=None) -> torch.Tensor:
    """Mean |rendered - observed| over the pixels with a valid observation (finite and > 0:
    0 marks a missing reading), in the unit of the inputs; NaN when there is none."""
    if rendered.shape != observed.shape:
        raise ValueError(f"depth images differ in shape: {tuple(rendered.shape)} and "
                         f"{tuple(observed.shape)}")
    valid = torch.isfinite(observed) & (observed > 0)
    if mask is not None:
        valid &= _as_mask(mask, observed.shape, observed.device)
    # Indexing first keeps missing (NaN) observations out of the graph altogether.
    return masked_mean((rendered[valid] - observed[valid]).abs(), None)


# --- LPIPS (only with weights already on disk) ---------------------------------------------
# File names of the torchvision ImageNet checkpoints that the lpips package's backbones load;
# torchvision looks for exactly these in <torch hub dir>/checkpoints before downloading.
LPIPS_BACKBONE_CHECKPOINTS = {
    "alex": "alexnet-owt-7be5be79.pth",
    "vgg": "vgg16-397923af.pth",
    "squeeze": "squeezenet1_1-b8a52dc0.pth",
}


def lpips_available(net: str = "alex") -> tuple[bool, str]:
    """Whether LPIPS can run without a download, and why not (or which weights it uses).

    Needs the `lpips` package, its shipped linear-layer weights, and the backbone's ImageNet
    checkpoint already in the torch hub cache: without network access a missing file cannot
    be fetched, and the check keeps torchvision from trying.
    """
    if net not in LPIPS_BACKBONE_CHECKPOINTS:
        raise ValueError(f"unknown LPIPS network {net!r}; choose from {sorted(LPIPS_BACKBONE_CHECKPOINTS)}")
    try:
        import lpips as lpips_package
    except ImportError as exc:
        return False, f"LPIPS not available: the 'lpips' package cannot be imported ({exc})"
    linear = Path(lpips_package.__file__).parent / "weights" / "v0.1" / f"{net}.pth"
    if not linear.is_file():
        return False, f"LPIPS not available: the lpips linear-layer weights {linear} are missing"
    backbone = Path(torch.hub.get_dir()) / "checkpoints" / LPIPS_BACKBONE_CHECKPOINTS[net]
    if not backbone.is_file():
        return False, (f"LPIPS not available: the {net} backbone weights {backbone} are not on disk "
                       "(no download is attempted)")
    return True, f"LPIPS ({net}) with backbone weights {backbone}"


@functools.cache
def _lpips_model(net: str, device: str):
    import lpips as lpips_package

    return lpips_package.LPIPS(net=net, verbose=False).to(device).eval()


def lpips(a: torch.Tensor, b: torch.Tensor, net: str = "alex") -> tuple[float | None, str]:
    """LPIPS distance between two (H, W, 3) images in [0, 1] (lower is more similar), with
    the reason string of lpips_available; the value is None when LPIPS is not available."""
    _check_pair(a, b)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"LPIPS takes (H, W, 3) colour images, got {tuple(a.shape)}")
    available, reason = lpips_available(net)
    if not available:
        return None, reason
    model = _lpips_model(net, str(a.device))
    # The network takes float32 (B, 3, H, W) in [-1, 1].
    x, y = (image.permute(2, 0, 1)[None].float() * 2 - 1 for image in (a, b))
    with torch.no_grad():
        return float(model(x, y).reshape(-1)[0]), reason
