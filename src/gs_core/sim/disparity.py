"""A Kinect-style depth model that works in disparity, distinct from n1's axial-error model.

A structured-light sensor measures where a projected dot pattern lands, by correlating a
small window of the IR image against the known pattern; depth is baseline * focal /
disparity. Its errors follow from that, rather than from a noise law on depth:

- lateral jitter: the best-matching window is often centred a fraction of a pixel off,
  so a pixel reports the depth of a neighbour (jagged silhouettes, depth bleeding across
  edges), after Handa et al.'s ICL-NUIM noise model (ICRA 2014);
- disparity noise and quantisation: sub-pixel matching is noisy and reported in 1/8 px
  steps (Khoshelham and Elberink, Sensors 2012), so the depth error grows with depth
  squared and depth comes in terraces;
- projector shadow: the projector sits a baseline to the camera's right (+x), so
  background just left of a nearer object receives no pattern and has no depth; its
  width is the disparity difference across the edge, computed exactly per image row;
- dropouts: no return at grazing incidence (the dots smear out), blotches where the
  pattern is lost (dark or shiny material, IR interference) and isolated speckle that
  grows with range as the return weakens.

Disparity is in pixels of the sensor's native 640-px-wide IR image; the simulated image
may be smaller, and image-space effects (jitter, shadow width) scale with its width.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .noise import BASELINE_FOCAL_M_PX, DISPARITY_STEP_PX, RANGE_M, depth_edges

NATIVE_WIDTH_PX = 640
LATERAL_SIGMA_PX = 0.5             # native pixels
DISPARITY_SIGMA_PX = 0.1           # native pixels: 0.9 cm at 2 m, 5.7 cm at 5 m
GRAZING_LIMIT_DEG = 78.0
BLOTCH_CELL_PX = 16                # native pixels per cell of the blotch field
BLOTCH_THRESHOLD = 2.0             # of the upsampled unit normal field: about 1 % of the image
SPECKLE_AT_4M = 0.004              # probability of an isolated dropout at 4 m (grows as depth^2)


def rounded_normal(rng: np.random.Generator, shape: tuple[int, ...], sigma: float) -> np.ndarray:
    """Samples of round(sigma * N(0, 1)) as float32, cut where the tail is below 1e-9.

    A pixel's window lands on a whole neighbour, so only the rounded shift matters; drawing
    it from one uniform by the rounded normal's cumulative probabilities costs a fraction
    of two Gaussian draws per pixel, the simulator's main expense otherwise.
    """
    reach = max(1, math.ceil(6.0 * sigma - 0.5))
    uniform = rng.random(shape, dtype=np.float32)
    shifts = np.full(shape, -float(reach), np.float32)
    for k in range(-reach, reach):
        below = 0.5 * (1.0 + math.erf((k + 0.5) / (sigma * math.sqrt(2.0))))   # P(round(sigma Z) <= k)
        shifts += uniform > below
    return shifts


def projector_shadow(disparity_px: np.ndarray) -> np.ndarray:
    """Pixels the projector cannot light, for disparity in image pixels (0 = no surface).

    A pixel at column u is lit along the projector column u - d(u). It is hidden if a
    pixel to its right in the same row lies on the same or an earlier projector column
    and is therefore nearer to the projector along that ray.
    """
    height, width = disparity_px.shape
    projector_column = np.arange(width, dtype=np.float32)[None, :] - disparity_px
    # min over u' > u of the projector column, by a running minimum from the right.
    from_right = np.minimum.accumulate(projector_column[:, ::-1], axis=1)[:, ::-1]
    nearest_right = np.full_like(projector_column, np.inf)
    nearest_right[:, :-1] = from_right[:, 1:]
    return (projector_column >= nearest_right) & (disparity_px > 0)


def grazing(depth: np.ndarray, fx: float, fy: float) -> np.ndarray:
    """Surfaces seen at more than GRAZING_LIMIT_DEG from their normal.

    The depth gradient over depth, in pixels scaled by the focal length, is the tangent of
    the angle between the line of sight and the surface normal (exactly so on the image's
    centre lines, nearly so elsewhere at these fields of view).
    """
    dz_du = np.zeros_like(depth)
    dz_dv = np.zeros_like(depth)
    dz_du[:, 1:-1] = 0.5 * (depth[:, 2:] - depth[:, :-2])
    dz_dv[1:-1] = 0.5 * (depth[2:] - depth[:-2])
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.hypot(dz_du * fx, dz_dv * fy) / depth
    return slope > np.tan(np.deg2rad(GRAZING_LIMIT_DEG))


def kinect_disparity_depth(depth: np.ndarray, rng: np.random.Generator, fx: float, fy: float) -> np.ndarray:
    """Depth (m, float32, 0 = no return) as a structured-light sensor would report `depth`."""
    height, width = depth.shape
    scale = width / NATIVE_WIDTH_PX
    depth = depth.astype(np.float32, copy=False)
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    shift_u, shift_v = rounded_normal(rng, (2,) + depth.shape, LATERAL_SIGMA_PX * scale)
    jittered = cv2.remap(depth, u + shift_u, v + shift_v, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)

    with np.errstate(divide="ignore"):
        disparity = np.where(jittered > 0, BASELINE_FOCAL_M_PX / jittered, 0.0).astype(np.float32)
    holes = (jittered <= 0) | projector_shadow(disparity * scale) | depth_edges(jittered) \
        | grazing(jittered, fx, fy)
    measured = disparity + DISPARITY_SIGMA_PX * rng.standard_normal(depth.shape, dtype=np.float32)
    steps = np.round(measured / DISPARITY_STEP_PX)
    holes |= steps <= 0

    cells = (max(1, round(height / (BLOTCH_CELL_PX * scale))), max(1, round(width / (BLOTCH_CELL_PX * scale))))
    field = rng.standard_normal(cells, dtype=np.float32)
    holes |= cv2.resize(field, (width, height), interpolation=cv2.INTER_CUBIC) > BLOTCH_THRESHOLD
    holes |= rng.random(depth.shape, dtype=np.float32) < SPECKLE_AT_4M * (jittered / 4.0) ** 2

    with np.errstate(divide="ignore"):
        reported = BASELINE_FOCAL_M_PX / (np.maximum(steps, 1.0) * DISPARITY_STEP_PX)
    holes |= (reported < RANGE_M[0]) | (reported > RANGE_M[1])
    return np.where(holes, 0.0, reported).astype(np.float32)
