"""Lens falloff (vignetting): a real camera's image darkens towards its corners, so one
surface seen at the centre in one frame and near the edge in the next is two brightnesses.
The model, per camera: image = scene * exp(a r^2 + b r^4), r the distance from the image
centre over the half-diagonal (resolution-independent), a and b in rig.yaml
(`vignetting: [a, b]`, CameraModel.vignetting); views divide it out (gs_core.views).

Estimated from a turn (`estimate`) where the calibration has none: consecutive frames of a
camera see most surfaces twice, at pixels the turn has moved apart, so the log-ratio of the
two brightnesses is f(r_now) - f(r_before) plus the two images' exposure ratio. The turn
comes from the encoder (its error of a tenth of a degree moves a pixel by less than the
falloff changes over it); the pairs are taken on smooth, unsaturated pixels with depth, and
(a, b) and each pair's exposure ratio come from one linear least-squares solve.
"""
from __future__ import annotations

import dataclasses
import itertools
import logging
from functools import lru_cache

import numpy as np

from .config import ExposureConfig
from .frames import RigFrameData
from .geometry import back_project, invert
from .rig import CameraModel, Rig
from .sources import FrameSource

log = logging.getLogger("rigsplat.vignetting")

SAMPLE_STRIDE = 4          # every 4th pixel in each direction
MAX_GRADIENT = 0.02        # grey-level change per pixel above which a pixel sits on an edge
BRIGHTNESS = (0.06, 0.94)  # pixels outside are near black or saturated


def radius_squared(height: int, width: int) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    return ((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2 +
                                                                          ((height - 1) / 2) ** 2)


def falloff(camera: CameraModel) -> np.ndarray:
    """H x W: how much darker than the scene the camera's image is at each pixel."""
    return _falloff(camera.height, camera.width, *camera.vignetting)


@lru_cache(maxsize=16)
def _falloff(height: int, width: int, a: float, b: float) -> np.ndarray:
    r2 = radius_squared(height, width)
    return np.exp(a * r2 + b * r2 * r2)


def _grey(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64).mean(-1) / 255.0


def estimate(rig: Rig, frames: list[RigFrameData], camera: str) -> tuple[float, float] | None:
    """(a, b) of one camera from consecutive frames of a turn; None with too few pairs."""
    cam = rig.camera(camera)
    r2_image = radius_squared(cam.height, cam.width)
    rows_r, rows_pair, values = [], [], []
    for pair, (before, now) in enumerate(zip(frames, frames[1:])):
        if not (np.isfinite(before.motor_angle) and np.isfinite(now.motor_angle)):
            continue
        turn = rig.motor_transform(now.motor_angle - before.motor_angle)
        # camera now -> camera before, in the rig's frame: the head turned by `turn`
        T_before_now = invert(cam.T_base_cam) @ turn @ cam.T_base_cam
        grey_now, grey_before = _grey(now.images[camera].rgb), _grey(before.images[camera].rgb)
        depth = now.images[camera].depth
        v, u = np.mgrid[0:cam.height:SAMPLE_STRIDE, 0:cam.width:SAMPLE_STRIDE].reshape(2, -1)
        z = depth[v, u].astype(np.float64)
        ok = np.isfinite(z) & (z > 0)
        u, v, z = u[ok], v[ok], z[ok]
        points = back_project(cam, u, v, z)
        points = points @ T_before_now[:3, :3].T + T_before_now[:3, 3]
        front = points[:, 2] > 1e-3
        u, v, points = u[front], v[front], points[front]
        ub = np.rint(points[:, 0] / points[:, 2] * cam.fx + cam.cx).astype(np.int64)
        vb = np.rint(points[:, 1] / points[:, 2] * cam.fy + cam.cy).astype(np.int64)
        inside = (ub >= 1) & (ub < cam.width - 1) & (vb >= 1) & (vb < cam.height - 1) & \
            (u >= 1) & (u < cam.width - 1) & (v >= 1) & (v < cam.height - 1)
        u, v, ub, vb = u[inside], v[inside], ub[inside], vb[inside]
        a, b = grey_now[v, u], grey_before[vb, ub]
        smooth = (_gradient(grey_now, u, v) < MAX_GRADIENT) & (_gradient(grey_before, ub, vb) < MAX_GRADIENT)
        bright = (a > BRIGHTNESS[0]) & (a < BRIGHTNESS[1]) & (b > BRIGHTNESS[0]) & (b < BRIGHTNESS[1])
        keep = smooth & bright
        if keep.sum() < 50:
            continue
        r_now, r_before = r2_image[v[keep], u[keep]], r2_image[vb[keep], ub[keep]]
        rows_r.append(np.stack([r_now - r_before, r_now ** 2 - r_before ** 2], axis=1))
        rows_pair.append(np.full(int(keep.sum()), len(rows_pair)))
        values.append(np.log(a[keep]) - np.log(b[keep]))
    if len(values) < 2:
        return None
    radial, pairs, y = np.concatenate(rows_r), np.concatenate(rows_pair), np.concatenate(values)
    design = np.zeros((len(y), 2 + len(values)))
    design[:, :2] = radial
    design[np.arange(len(y)), 2 + pairs] = 1.0         # each pair's exposure ratio
    for _ in range(2):                                 # again without the pairs the first fit leaves far off
        solution, *_ = np.linalg.lstsq(design, y, rcond=None)
        residual = y - design @ solution
        spread = 1.4826 * np.median(np.abs(residual - np.median(residual)))
        keep = np.abs(residual) <= 3 * max(spread, 1e-4)
        design, y = design[keep], y[keep]
    return float(solution[0]), float(solution[1])


def _gradient(grey: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.maximum(np.abs(grey[v, u + 1] - grey[v, u - 1]), np.abs(grey[v + 1, u] - grey[v - 1, u])) * 0.5


def calibrated_source(source: FrameSource, config: ExposureConfig, reread: bool = False) -> FrameSource:
    """The source with each camera's vignetting estimated from its first frames, where the
    calibration gives none and `config.vignetting` is "estimate"; a falloff under
    `vignetting_min_falloff` at the corners is taken as none. The frames read for it are
    replayed, or with `reread`, read again by the run (a profile of the run's own pass)."""
    if config.vignetting != "estimate" or any(any(cam.vignetting) for cam in source.rig.cameras):
        return source
    frames = source.frames()
    first = list(itertools.islice(frames, config.vignetting_frames))
    cameras = []
    for cam in source.rig.cameras:
        fit = estimate(source.rig, first, cam.name) if len(first) >= 3 else None
        if fit is not None and 1.0 - np.exp(fit[0] + fit[1]) >= config.vignetting_min_falloff:
            log.info("camera %s: vignetting estimated from %d frames: %.0f %% darker at the corners "
                     "(a %.3f, b %.3f)", cam.name, len(first), 100 * (1 - np.exp(sum(fit))), *fit)
            cam = dataclasses.replace(cam, vignetting=fit)
        cameras.append(cam)
    rig = dataclasses.replace(source.rig, cameras=tuple(cameras))
    if reread:
        return dataclasses.replace(source, rig=rig)

    def replay():
        yield from first
        yield from frames

    started = [False]

    def frames_again():
        # the first call continues the iterator already opened; later calls (--loop) start over
        if not started[0]:
            started[0] = True
            return replay()
        return source.frames()

    return dataclasses.replace(source, rig=rig, frames=frames_again)
