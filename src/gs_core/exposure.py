"""Each camera image's brightness, brought to the map's: auto-exposure changes it from frame
to frame, and a map fitted to raw images paints the changes into its colours.

The model is affine per image, observed = gain * radiance + bias (as DSO and MonoGS have
it), with the bias held at 0: fitted by least squares against the map, frame after frame,
the pair drifts (the render's own error shrinks each slope a little, and the map takes in
the stretched image: on a clean n1 turn the middle camera's gain fell from 0.90 to 0.79 in
20 frames), where the gain alone, as a ratio of means, stays unbiased. The fit compares
the map's render at the image's pose with the image, both at 1/n size, over the pixels the
map covers and whose depth agrees with the render's (a surface the map knows); an image
the map hardly covers yet keeps gain 1. The estimate is stored with the image
(CameraImage.exposure), and its views (gs_core.views) are in the map's brightness; the
recorded pixels stay as they were.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .config import ExposureConfig
from .frames import RigFrameData
from .raster import render
from .rig import Rig
from .views import View, downsample, frame_views

COVERED = 0.99              # silhouette above which the render is the map's, not the background
DEPTH_AGREEMENT = 0.05      # relative depth difference within which render and image see one surface
OUTLIER_SIGMAS = 3.0        # the second pass drops pixels this many MADs off the first fit


def fit_gain(rendered: torch.Tensor, observed: torch.Tensor, min_pixels: int) -> float | None:
    """gain with observed ~ gain * rendered: the ratio of the means (again without the pixels
    the first estimate leaves far off); None with fewer than min_pixels pairs. Noise in either
    image leaves a ratio of means unbiased, where a least-squares slope shrinks towards 0 by
    the render's own error (regression dilution)."""
    x, y = rendered.double().flatten(), observed.double().flatten()
    keep = torch.ones_like(x, dtype=torch.bool)
    gain = None
    for _ in range(2):
        if int(keep.sum()) < min_pixels or float(x[keep].sum()) <= 1e-6:
            return None
        gain = float(y[keep].sum() / x[keep].sum())
        keep = keep & _inliers(y - gain * x, keep)
    return gain


def fit_affine(rendered: torch.Tensor, observed: torch.Tensor, min_pixels: int) -> tuple[float, float] | None:
    """(gain, bias) with observed ~ gain * rendered + bias, from paired grey levels (least
    squares, again without the pixels the first fit leaves far off: misregistered edges,
    specularities); None with fewer than min_pixels pairs."""
    x, y = rendered.double().flatten(), observed.double().flatten()
    keep = torch.ones_like(x, dtype=torch.bool)
    fit = None
    for _ in range(2):
        if int(keep.sum()) < min_pixels:
            return None
        xs, ys = x[keep], y[keep]
        variance = ((xs - xs.mean()) ** 2).mean()
        if variance < 1e-8:                      # a flat patch says nothing about the gain
            return None
        gain = float(((xs - xs.mean()) * (ys - ys.mean())).mean() / variance)
        bias = float(ys.mean() - gain * xs.mean())
        fit = gain, bias
        keep = keep & _inliers(y - (gain * x + bias), keep)
    return fit


def _inliers(residual: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Residuals within OUTLIER_SIGMAS robust sigmas (MAD) of the kept ones' median."""
    centre = residual[keep].median()
    spread = 1.4826 * (residual[keep] - centre).abs().median()
    return (residual - centre).abs() <= OUTLIER_SIGMAS * max(float(spread), 1e-4)


class ExposureEstimator:
    """Fits each camera image of a frame against a map rendered at a pose."""

    def __init__(self, rig: Rig, config: ExposureConfig, backend: str, device: torch.device, max_depth: float):
        self.rig = rig
        self.config = config
        self.backend = backend
        self.device = device
        self.max_depth = max_depth
        self.fitted = 0          # images given a fitted exposure
        self.kept = 0            # images left at gain 1 (too little map in view, or a refused fit)

    @property
    def enabled(self) -> bool:
        return self.config.mode == "gain"

    def estimate(self, frame: RigFrameData, gmap, T_world_rig: np.ndarray,
                 reference: tuple[RigFrameData, np.ndarray] | None = None) -> RigFrameData:
        """The frame with each camera image's exposure fitted against `gmap` at T_world_rig.

        reference: a frame the map was fitted to, with its pose. The map renders a little
        brighter than the images it was fitted to (0.2 % at full size, 0.5 % at 1/4, on a
        clean turn); fitted frame after frame against a map that then takes the brightened
        image in, that bias compounds (the middle camera's gain fell to 0.95 in 20 frames).
        Divided by the same fit on the reference's own images, it cancels."""
        if not self.enabled or gmap is None or len(gmap) == 0:
            return frame
        gains = self._gains(self._raw(frame), gmap, T_world_rig)
        if reference is not None:
            own = self._gains(reference[0], gmap, reference[1])
            gains = {name: None if gain is None or own.get(name) is None else gain / own[name]
                     for name, gain in gains.items()}
        images = dict(frame.images)
        for name, gain in gains.items():
            if gain is None or abs(gain - 1.0) > self.config.max_gain_change:
                self.kept += 1
                gain = None
            else:
                self.fitted += 1
            images[name] = dataclasses.replace(images[name], exposure=None if gain is None else (gain, 0.0))
        return dataclasses.replace(frame, images=images)

    @staticmethod
    def _raw(frame: RigFrameData) -> RigFrameData:
        return dataclasses.replace(frame, images={name: dataclasses.replace(image, exposure=None)
                                                  for name, image in frame.images.items()})

    def _gains(self, frame: RigFrameData, gmap, T_world_rig: np.ndarray) -> dict[str, float | None]:
        """Each camera image's gain against the map's render (its own exposure, if any, applied first)."""
        views = frame_views(self.rig, frame, self.device, self.max_depth)
        small = {name: downsample(view, self.config.render_downsample) for name, view in views.items()}
        with torch.no_grad():
            outputs = render(gmap, [v.camera for v in small.values()], T_world_rig, backend=self.backend)
        return {name: self._fit(view, output) for (name, view), output in zip(small.items(), outputs)}

    def _fit(self, view: View, output) -> float | None:
        covered = output.silhouette > COVERED
        rendered_depth = output.depth / output.silhouette.clamp(min=1e-6)
        agree = (view.depth > 0) & ((rendered_depth - view.depth).abs() <= DEPTH_AGREEMENT * view.depth)
        mask = covered & agree
        return fit_gain(output.color[mask].mean(-1) / output.silhouette[mask], view.color[mask].mean(-1),
                        self.config.min_pixels)
