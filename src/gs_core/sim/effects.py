"""What real RGB-D cameras do to their images that a renderer does not: their own clocks,
auto-exposure, lens falloff and blur, sensor noise, compression, and depth that ends at a
range and sits a little off its colour image. Each effect is off at zero; `REALISTIC` is
the r1 variant's set, from the sensors' data sheets (see its comments).

Timing is applied by the simulator (an image rendered at the pose of its own exposure);
the rest here, on the rendered images, in a fixed order: optics (vignetting, blur), then
exposure, then shot and read noise, then 8-bit quantisation and JPEG; depth: range, then
the registration offset.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class CameraEffects:
    # ms each camera's colour exposes after the frame's trigger (up, mid, down by rig order);
    # the middle camera's colour is the frame's stamp, so its offset moves the whole frame.
    color_offsets_ms: tuple[float, ...] = ()
    # ms each camera's depth exposes after its own colour: RGB off the depth trigger.
    depth_offsets_ms: tuple[float, ...] = ()
    # ms each camera's images were exposed after the stamps they carry (a driver's latency, a
    # host clock): what rig.yaml's time_offset_s corrects. The middle camera's stays 0: its
    # colour stamp is the frame's.
    clock_offsets_ms: tuple[float, ...] = ()
    exposure: float = 0.0           # per-image gain drawn from 1 +- this (uniform), bias +- 4x this in DN/255
    vignetting: float = 0.0         # brightness lost at the image corners (cos^4-like radial falloff)
    blur_px: float = 0.0            # Gaussian lens/demosaicing blur, sigma in pixels
    full_well: float = 0.0          # electrons at white: shot noise sigma = 255 / sqrt(full_well) there
    read_noise_dn: float = 0.0      # Gaussian read noise, in 8-bit levels
    jpeg_quality: int = 0           # 0: none; else a JPEG round trip at this quality
    depth_max_m: float = 0.0        # 0: no range limit; else readings beyond are lost
    depth_shift_px: float = 0.0     # depth registered this far off its colour image (along x, whole pixels)

    def __post_init__(self):
        for name in ("exposure", "vignetting", "blur_px", "full_well", "read_noise_dn", "depth_max_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"camera effect {name} must be a non-negative number, got {value!r}")
        if not 0 <= self.exposure < 0.5 or not 0 <= self.vignetting < 1:
            raise ValueError(f"exposure must be in [0, 0.5) and vignetting in [0, 1), got {self.exposure!r}, "
                             f"{self.vignetting!r}")
        if not 0 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be 0 (off) to 100, got {self.jpeg_quality!r}")
        for name in ("color_offsets_ms", "depth_offsets_ms", "clock_offsets_ms"):
            if not all(math.isfinite(v) and abs(v) < 500 for v in getattr(self, name)):
                raise ValueError(f"{name} must be finite milliseconds under 500, got {getattr(self, name)!r}")
        if not math.isfinite(self.depth_shift_px) or abs(self.depth_shift_px) > 4:
            raise ValueError(f"depth_shift_px must be within +-4, got {self.depth_shift_px!r}")

    @property
    def photometric(self) -> bool:
        return bool(self.exposure or self.vignetting or self.blur_px or self.full_well or self.read_noise_dn
                    or self.jpeg_quality)

    def color_offset_s(self, camera_index: int) -> float:
        return _at(self.color_offsets_ms, camera_index) * 1e-3

    def depth_offset_s(self, camera_index: int) -> float:
        return _at(self.depth_offsets_ms, camera_index) * 1e-3

    def clock_offset_s(self, camera_index: int) -> float:
        return _at(self.clock_offsets_ms, camera_index) * 1e-3


def _at(values: tuple[float, ...], index: int) -> float:
    return float(values[index]) if index < len(values) else 0.0


# r1's magnitudes, from what the sensors' data sheets and drivers give:
REALISTIC = CameraEffects(
    # Three free-running RealSense D435s: their frame starts drift apart by up to half a
    # period without a sync cable; even with one, the RGB sensor (OV2740, rolling shutter)
    # is not on the depth trigger. Up 9 ms late, down 14 ms early, depth 6 ms before colour.
    color_offsets_ms=(9.0, 0.0, -14.0),
    depth_offsets_ms=(-6.0, -6.0, -6.0),
    # Auto-exposure on a turning rig: the scene's brightness changes with the view; +-10 %
    # gain frame to frame is what D435 AE gives between a window and a wall.
    exposure=0.10,
    # The D435 RGB lens (69 x 42 degrees): about 25 % relative illumination loss at the corners.
    vignetting=0.25,
    # Bayer demosaicing and the lens's MTF: about 0.6 px.
    blur_px=0.6,
    # 1.4 um pixels: a few thousand electrons at full well, plus read noise of about 1.5 levels.
    full_well=4000.0,
    read_noise_dn=1.5,
    # image_transport's compressed publisher defaults to JPEG quality 80.
    jpeg_quality=80,
    # D435: under 2 % error to 2 m; beyond about 3.5 m indoors its depth breaks up.
    depth_max_m=3.5,
    # aligned_depth_to_color with a factory calibration: about a pixel off at 320 x 240.
    depth_shift_px=1.0,
)


def vignette(height: int, width: int, strength: float) -> np.ndarray:
    """H x W gain: 1 at the centre, 1 - strength at the corners, cos^4-like in between."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    r2 = ((x - (width - 1) / 2) ** 2 + (y - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2 + ((height - 1) / 2) ** 2)
    return 1.0 - strength * r2 * (2.0 - r2) if strength else np.ones((height, width))


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return image
    radius = max(1, int(math.ceil(3 * sigma)))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    padded = np.pad(image, ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    rows = sum(w * padded[:, k:k + image.shape[1]] for k, w in enumerate(taps))
    return sum(w * rows[k:k + image.shape[0]] for k, w in enumerate(taps))


def apply_color(rgb: np.ndarray, effects: CameraEffects, rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """(the camera's image, its exposure gain, its bias in [0, 1] units) from a rendered one."""
    image = rgb.astype(np.float64) / 255.0
    if effects.vignetting:
        image = image * vignette(*image.shape[:2], effects.vignetting)[..., None]
    image = gaussian_blur(image, effects.blur_px)
    gain, bias = 1.0, 0.0
    if effects.exposure:
        gain = 1.0 + rng.uniform(-effects.exposure, effects.exposure)
        bias = rng.uniform(-4.0, 4.0) * effects.exposure / 255.0
        image = image * gain + bias
    image = np.clip(image, 0.0, 1.0)
    if effects.full_well:
        electrons = rng.poisson(image * effects.full_well)
        image = electrons / effects.full_well
    if effects.read_noise_dn:
        image = image + rng.normal(0.0, effects.read_noise_dn / 255.0, image.shape)
    out = np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)
    if effects.jpeg_quality:
        out = jpeg_round_trip(out, int(effects.jpeg_quality))
    return out, gain, bias


def jpeg_round_trip(rgb: np.ndarray, quality: int) -> np.ndarray:
    import cv2
    ok, data = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1].copy()


def apply_depth(depth: np.ndarray, effects: CameraEffects) -> np.ndarray:
    out = depth
    if effects.depth_max_m:
        out = np.where(out <= effects.depth_max_m, out, 0.0).astype(np.float32)
    if effects.depth_shift_px:
        # Nearest-pixel registration error: a real aligner's is sub-pixel, and averaging
        # across edges would invent surfaces, so the shift resamples without blending.
        shift = effects.depth_shift_px
        x = np.arange(out.shape[1]) - shift
        source = np.clip(np.rint(x).astype(int), 0, out.shape[1] - 1)
        out = out[:, source]
        outside = (x < -0.5) | (x > out.shape[1] - 0.5)
        out[:, outside] = 0.0
    return out
