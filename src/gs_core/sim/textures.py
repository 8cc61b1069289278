"""Texture images for the simulated scenes: real photographs plus a few procedural materials.

Every texture is a TEX_SIZE x TEX_SIZE RGB uint8 image so that all of them fit one GL
texture array; pictures with another aspect ratio are stretched here and un-stretched by
the physical size of the quad that shows them. The photographs are the ones bundled in
scikit-image's data folder (read from disk, nothing is downloaded). Procedural textures
use a fixed seed: a scene looks the same whatever seed the simulator is given.
"""
from __future__ import annotations

from functools import lru_cache
from importlib import resources

import cv2
import numpy as np
import skimage.io

TEX_SIZE = 512
_PROCEDURAL_SEED = 20240611


def photo(name: str) -> np.ndarray:
    """A bundled photograph as a TEX_SIZE square RGB image (alpha composited onto white)."""
    return _fit(_read_photo(name))


def photo_aspect(name: str) -> float:
    """Width / height of the original photograph, so a quad can show it undistorted."""
    height, width = _read_photo(name).shape[:2]
    return width / height


@lru_cache(maxsize=None)
def _read_photo(name: str) -> np.ndarray:
    # skimage.io rather than cv2: libpng (in cv2) warns on stderr about page.png's colour profile.
    image = skimage.io.imread(str(resources.files("skimage.data").joinpath(name)))
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        alpha = image[:, :, 3:4].astype(np.float32) / 255.0
        image = (image[:, :, :3] * alpha + 255.0 * (1.0 - alpha)).astype(np.uint8)
    return image


def _fit(image: np.ndarray) -> np.ndarray:
    return cv2.resize(image, (TEX_SIZE, TEX_SIZE), interpolation=cv2.INTER_AREA)


def gradient_map(gray: np.ndarray, dark, light, contrast: float = 1.0) -> np.ndarray:
    """Colourise a grey image between two RGB colours, contrast scaled about its mean.

    Turns one grey photograph (brick, gravel, grass) into several materials and lets a
    surface keep a faint, realistic texture (plaster, paint) instead of none at all.
    """
    g = gray.astype(np.float32) / 255.0
    g = np.clip(0.5 + (g - g.mean()) * contrast, 0.0, 1.0)[:, :, None]
    dark = np.asarray(dark, np.float32)
    light = np.asarray(light, np.float32)
    return np.clip(dark + (light - dark) * g, 0, 255).astype(np.uint8)


def grey_photo(name: str) -> np.ndarray:
    return photo(name).mean(axis=2)


def plain() -> np.ndarray:
    """White: the painted, texture-less surfaces (coloured by the quad's tint)."""
    return np.full((TEX_SIZE, TEX_SIZE, 3), 255, np.uint8)


def _smooth_noise(rng: np.random.Generator, sigma_xy: tuple[float, float]) -> np.ndarray:
    """Zero-mean, unit-std noise blurred by (sigma_x, sigma_y) pixels.

    It need not tile: the renderer repeats textures mirrored, which is seamless anyway.
    """
    noise = rng.standard_normal((TEX_SIZE, TEX_SIZE)).astype(np.float32)
    noise = cv2.GaussianBlur(noise, (0, 0), sigmaX=sigma_xy[0], sigmaY=sigma_xy[1],
                             borderType=cv2.BORDER_REFLECT)
    return (noise - noise.mean()) / (noise.std() + 1e-6)


def wood_planks(base_rgb, planks: int = 6, seed_offset: int = 0) -> np.ndarray:
    """Floorboards / veneer: per-plank tone, grain along u, dark joints and staggered ends."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + seed_offset)
    grain = 0.6 * _smooth_noise(rng, (40.0, 1.2)) + 0.4 * _smooth_noise(rng, (6.0, 0.8))
    rows = np.arange(TEX_SIZE)
    plank = rows * planks // TEX_SIZE
    shade = np.ones((TEX_SIZE, TEX_SIZE), np.float32)
    shade *= (1.0 + 0.12 * rng.standard_normal(planks))[plank][:, None]
    shade *= 1.0 + 0.07 * grain
    first_rows = np.flatnonzero(np.diff(plank, prepend=-1))
    shade[np.concatenate([first_rows, first_rows + 1]), :] *= 0.45
    cols = np.arange(TEX_SIZE)
    for p in range(planks):
        joint = int(rng.integers(0, TEX_SIZE))
        band = np.flatnonzero(plank == p)[:, None]
        near_joint = np.abs(cols - joint) < 2
        shade[band, np.flatnonzero(near_joint)] *= 0.5
        # The far side of each joint is another board, with its own tone.
        shade[band, np.flatnonzero(cols > joint)] *= 1.0 + 0.1 * rng.standard_normal()
    rgb = np.asarray(base_rgb, np.float32)[None, None, :] * shade[:, :, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def book_spines() -> np.ndarray:
    """A shelf's worth of books: spines of random width, height, colour and label band."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + 1)
    palette = np.array([[150, 30, 35], [30, 60, 120], [35, 95, 50], [200, 170, 60], [90, 50, 30],
                        [220, 215, 200], [40, 40, 45], [160, 80, 30], [100, 120, 150], [120, 30, 90]],
                       np.float32)
    image = np.empty((TEX_SIZE, TEX_SIZE, 3), np.float32)
    image[:] = (45, 35, 28)          # the shelf's back panel, seen above shorter books
    u = 0
    while u < TEX_SIZE:
        width = int(rng.integers(10, 34))
        top = int(rng.integers(0, TEX_SIZE // 4))
        colour = palette[rng.integers(len(palette))] * rng.uniform(0.8, 1.15)
        spine = image[top:, u:u + width]
        spine[:] = colour
        label = int(rng.integers(TEX_SIZE // 3, TEX_SIZE // 2))
        spine[label - top:label - top + 40, 3:-3] = 0.4 * colour + 150
        spine[:, :1] *= 0.5
        u += width
    image *= (1.0 + 0.05 * _smooth_noise(rng, (1.0, 20.0)))[:, :, None]
    return np.clip(image, 0, 255).astype(np.uint8)


def fabric(base_rgb) -> np.ndarray:
    """Woven upholstery: a fine twill pattern over slow colour variation."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + 2)
    v, u = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
    weave = 0.5 + 0.5 * np.sin((u + v) * (2 * np.pi / 6.0)) * np.sin((u - v) * (2 * np.pi / 16.0))
    shade = 0.85 + 0.12 * weave + 0.06 * _smooth_noise(rng, (12.0, 12.0)) \
        + 0.05 * _smooth_noise(rng, (1.0, 1.0))
    rgb = np.asarray(base_rgb, np.float32)[None, None, :] * shade[:, :, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def brushed_metal(base_rgb) -> np.ndarray:
    """Filing cabinets and monitor bezels: streaks along u, deliberately weak contrast."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + 3)
    shade = 1.0 + 0.04 * _smooth_noise(rng, (60.0, 0.7)) + 0.03 * _smooth_noise(rng, (30.0, 30.0))
    rgb = np.asarray(base_rgb, np.float32)[None, None, :] * shade[:, :, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def ceiling_tiles() -> np.ndarray:
    """A suspended office ceiling: speckled acoustic tiles in a metal grid (one tile per texture)."""
    speckle = gradient_map(grey_photo("gravel.png"), (200, 200, 195), (245, 245, 240), contrast=0.8)
    image = speckle.astype(np.float32)
    rim = TEX_SIZE // 64
    image[:rim, :] = image[-rim:, :] = image[:, :rim] = image[:, -rim:] = (150, 150, 155)
    return image.astype(np.uint8)


def drawer_front(base_rgb) -> np.ndarray:
    """One cabinet drawer: metal face with a recessed handle, tiled one per drawer."""
    image = brushed_metal(base_rgb).astype(np.float32)
    edge = TEX_SIZE // 40
    image[:edge, :] *= 0.6
    image[-edge:, :] *= 0.6
    image[:, :edge] *= 0.75
    image[:, -edge:] *= 0.75
    top, bottom = int(TEX_SIZE * 0.18), int(TEX_SIZE * 0.28)
    left, right = int(TEX_SIZE * 0.35), int(TEX_SIZE * 0.65)
    image[top:bottom, left:right] = (40, 40, 45)
    return image.astype(np.uint8)


def framed(image: np.ndarray, frame_rgb, border: float = 0.05) -> np.ndarray:
    """A picture with a frame painted around it, so a picture's edge is always visible."""
    out = image.copy()
    b = max(2, int(TEX_SIZE * border))
    out[:b, :] = out[-b:, :] = out[:, :b] = out[:, -b:] = frame_rgb
    return out


def screen(image: np.ndarray) -> np.ndarray:
    """A monitor or TV: the picture slightly dimmed inside a black bezel."""
    return framed((image.astype(np.float32) * 0.9).astype(np.uint8), (20, 20, 22), border=0.04)


def pegboard(base_rgb, pitch: int = 24, hole: int = 5) -> np.ndarray:
    """Perforated hardboard: a regular grid of dark holes over faint fibre texture."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + 4)
    shade = 1.0 + 0.05 * _smooth_noise(rng, (3.0, 3.0))
    rgb = np.asarray(base_rgb, np.float32)[None, None, :] * shade[:, :, None]
    v, u = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE]
    holes = ((u % pitch - pitch // 2) ** 2 + (v % pitch - pitch // 2) ** 2) <= (hole // 2) ** 2 + 1
    rgb[holes] *= 0.2
    return np.clip(rgb, 0, 255).astype(np.uint8)


def corrugated(base_rgb, ribs: int = 16) -> np.ndarray:
    """A roller door or sheet-metal wall: horizontal ribs shaded as if lit from above, with grime."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + 5)
    v = np.arange(TEX_SIZE, dtype=np.float32)[:, None]
    ribs_shade = 0.85 + 0.15 * np.sin(v * (2 * np.pi * ribs / TEX_SIZE))
    shade = ribs_shade * (1.0 + 0.06 * _smooth_noise(rng, (25.0, 8.0)) + 0.03 * _smooth_noise(rng, (80.0, 0.8)))
    rgb = np.asarray(base_rgb, np.float32)[None, None, :] * shade[:, :, None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


def stained(image: np.ndarray, stains: int = 14, seed_offset: int = 6) -> np.ndarray:
    """A surface with dark, soft-edged blots (oil on concrete), so a plain floor has landmarks."""
    rng = np.random.default_rng(_PROCEDURAL_SEED + seed_offset)
    v, u = np.mgrid[0:TEX_SIZE, 0:TEX_SIZE].astype(np.float32)
    shade = np.ones((TEX_SIZE, TEX_SIZE), np.float32)
    for _ in range(stains):
        cu, cv_, radius = rng.uniform(0, TEX_SIZE), rng.uniform(0, TEX_SIZE), rng.uniform(8, 40)
        shade *= 1.0 - rng.uniform(0.2, 0.5) * np.exp(-((u - cu) ** 2 + (v - cv_) ** 2) / (2 * radius ** 2))
    return np.clip(image.astype(np.float32) * shade[:, :, None], 0, 255).astype(np.uint8)
