"""Camera images with lens distortion, made pinhole: a camera_info with non-zero `D` is
undistorted onto its own `K` (colour bilinear, depth nearest-neighbour so that no depth is
blended across an edge; pixels that map outside the image are 0). Models: plumb_bob and
rational_polynomial (OpenCV's radial-tangential), equidistant (OpenCV's fisheye); any other
model with a non-zero `D` is refused."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from gs_core.rig import CameraModel

RADIAL_TANGENTIAL = ("plumb_bob", "rational_polynomial", "")
FISHEYE = ("equidistant", "fisheye")


class DistortionError(ValueError):
    """A distortion model that cannot be undistorted."""


def is_distorted(cam: CameraModel) -> bool:
    return bool(np.any(np.asarray(cam.D, dtype=np.float64) != 0.0))


class Undistorter:
    """The remap of one camera; `camera` is its model after undistortion (D all zero)."""

    def __init__(self, cam: CameraModel):
        import cv2
        D = np.asarray(cam.D, dtype=np.float64)
        size = (int(cam.width), int(cam.height))
        K = np.asarray(cam.K, dtype=np.float64)
        model = cam.distortion_model
        if model in RADIAL_TANGENTIAL and len(D) in (4, 5, 8, 12, 14):
            self._maps = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
        elif model in FISHEYE and len(D) == 4:
            self._maps = cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), K, size, cv2.CV_32FC1)
        else:
            raise DistortionError(f"camera {cam.name}: distortion model {model!r} with {len(D)} non-zero "
                                  f"coefficients {D.tolist()} (undistorted: plumb_bob, rational_polynomial, "
                                  f"equidistant); rectify the images upstream or record the pinhole stream")
        self.camera = replace(cam, distortion_model="plumb_bob", D=(0.0,) * 5)

    def color(self, rgb: np.ndarray) -> np.ndarray:
        import cv2
        return cv2.remap(rgb, *self._maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        import cv2
        return cv2.remap(depth, *self._maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def image(self, kind: str, pixels: np.ndarray) -> np.ndarray:
        return self.color(pixels) if kind == "color" else self.depth(pixels)


def undistorter_for(cam: CameraModel) -> Undistorter | None:
    """None for a camera without distortion; raises DistortionError for one it cannot undo."""
    return Undistorter(cam) if is_distorted(cam) else None
