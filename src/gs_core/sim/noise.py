"""The `n1` noise model: a wobbling motor axis and Kinect-like depth and colour noise.

(`n2` adds encoder and base drift, see drift.py; disparity.py has another depth model.)

Pose: each frame the rig turns about a slightly wrong axis by a slightly wrong angle
while the encoder still reports the nominal angle, so the true pose jitters around the
calibrated one and tracking has something to correct. Each perturbation has a random
direction and a magnitude drawn uniformly from the ranges below.

Depth, after the structured-light sensors the paper's datasets were recorded with:
axial Gaussian error growing with the square of depth (Nguyen, Izadi and Lovell, 3DIMPVT
2012), then quantisation of disparity to the sensor's 1/8-pixel step (Khoshelham and
Elberink, Sensors 2012), and no return where depth jumps (the projector's shadow and
mixed pixels at object edges) or outside the working range.
"""
from __future__ import annotations

import numpy as np

from ..geometry import rotation_about_axis, rotation_about_line
from ..rig import Rig

AXIS_OFFSET_M = (0.001, 0.003)
AXIS_TILT_DEG = (0.1, 0.3)
ANGLE_ERROR_DEG = (0.05, 0.1)

# Kinect v1: 7.5 cm projector baseline, 580 px focal length at its native 640 x 480.
# Its disparity comes from that image, whatever resolution the simulated one has.
BASELINE_FOCAL_M_PX = 0.075 * 580.0
DISPARITY_STEP_PX = 1.0 / 8.0
RANGE_M = (0.3, 8.0)
# A jump to a 4-neighbour larger than this fraction of the depth counts as an edge.
EDGE_JUMP_RELATIVE = 0.04
COLOUR_SIGMA = 2.0


def axial_sigma(depth: np.ndarray) -> np.ndarray:
    """Standard deviation (m) of the axial depth error at `depth` (Nguyen et al.)."""
    return 0.0012 + 0.0019 * (depth - 0.4) ** 2


def perturbed_motor_transform(rig: Rig, angle: float, rng: np.random.Generator) -> np.ndarray:
    """Rot(axis', angle'): the turn about a randomly displaced, tilted axis by a perturbed angle."""
    direction = rig.axis_direction / np.linalg.norm(rig.axis_direction)
    offset_dir = random_perpendicular(direction, rng)
    point = rig.axis_point + offset_dir * rng.uniform(*AXIS_OFFSET_M)
    tilt_axis = random_perpendicular(direction, rng)
    tilt = np.deg2rad(rng.uniform(*AXIS_TILT_DEG))
    tilted = rotation_about_axis(tilt_axis, tilt) @ direction
    angle_error = np.deg2rad(rng.uniform(*ANGLE_ERROR_DEG)) * rng.choice((-1.0, 1.0))
    return rotation_about_line(point, tilted, angle + angle_error)


def random_perpendicular(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A unit vector perpendicular to `direction`, uniformly distributed around it."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(direction[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(direction, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(direction, e1)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    return np.cos(phi) * e1 + np.sin(phi) * e2


def depth_edges(depth: np.ndarray) -> np.ndarray:
    """Pixels whose depth jumps to a 4-neighbour by more than EDGE_JUMP_RELATIVE of their own."""
    edges = np.zeros(depth.shape, bool)
    jump_v = np.abs(np.diff(depth, axis=0)) > EDGE_JUMP_RELATIVE * np.minimum(depth[1:], depth[:-1])
    jump_u = np.abs(np.diff(depth, axis=1)) > EDGE_JUMP_RELATIVE * np.minimum(depth[:, 1:], depth[:, :-1])
    # Both sides of a jump lose their return, as mixed pixels do on a real sensor.
    edges[1:] |= jump_v
    edges[:-1] |= jump_v
    edges[:, 1:] |= jump_u
    edges[:, :-1] |= jump_u
    return edges


def kinect_depth(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy, quantised depth with 0 where the sensor would return nothing."""
    valid = (depth > 0) & ~depth_edges(depth)
    noisy = depth + axial_sigma(depth) * rng.standard_normal(depth.shape, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.round(BASELINE_FOCAL_M_PX / (noisy * DISPARITY_STEP_PX))
        quantised = BASELINE_FOCAL_M_PX / (steps * DISPARITY_STEP_PX)
    valid &= (noisy > 0) & (quantised >= RANGE_M[0]) & (quantised <= RANGE_M[1])
    return np.where(valid, quantised, 0.0).astype(np.float32)


def colour_noise(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Light per-channel sensor noise, rounded back to uint8."""
    noisy = rgb + COLOUR_SIGMA * rng.standard_normal(rgb.shape, dtype=np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
